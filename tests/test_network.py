"""Stage 3 networks: shapes, gradients, VGG16 naming, patch sweep, checkpoints, ONNX parity."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from binseg._checks import InputError  # noqa: E402
from binseg.config import PreprocessConfig  # noqa: E402
from binseg.network.build import MODELS, create_model, model_hyper_defaults  # noqa: E402
from binseg.network.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from binseg.network.fcn8s import load_vgg16_backbone  # noqa: E402
from binseg.network.pcnn import extract_patches  # noqa: E402
from binseg.network.predict import logits_to_mask, predict_logits, predict_mask  # noqa: E402

torch.set_num_threads(1)

#: torchvision.models.vgg16().state_dict() keys of the encoder, written out by hand (conv layers of
#: features at indices 0 2 | 5 7 | 10 12 14 | 17 19 21 | 24 26 28, ReLU and pooling in between).
TORCHVISION_VGG16_FEATURES = [
    f"features.{index}.{kind}" for index in (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
    for kind in ("weight", "bias")]
#: Tiny but complete variants, so the tests run in well under a second each.
TINY = {"unet": dict(base_channels=4, levels=3), "fcn8s": dict(fc_channels=16), "pcnn": dict(patch_size=5, channels=4)}


def test_registry_lists_three_models():
    assert sorted(MODELS) == ["fcn8s", "pcnn", "unet"]


@pytest.mark.parametrize("arch", ["unet", "fcn8s"])
def test_output_matches_frame_and_gradients_flow(arch):
    torch.manual_seed(0)
    model = create_model(arch, **TINY[arch])
    frames = torch.randn(2, 1, 32, 32)
    logits = model(frames)
    assert logits.shape == (2, 2, 32, 32)
    assert torch.isfinite(logits).all()
    logits.square().mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    assert any(p.grad.abs().sum() > 0 for p in model.parameters())


def test_separable_unet_uses_depthwise_and_pointwise_convolutions():
    plain = create_model("unet", base_channels=8, levels=2)
    separable = create_model("unet", base_channels=8, levels=2, separable=True)
    convs = [m for m in separable.modules() if isinstance(m, torch.nn.Conv2d)]
    depthwise = [m for m in convs if m.groups > 1]
    # Every 3x3 block after the stem is depthwise (groups = channels) + 1x1: down 1 (8) + 2 (8, 16),
    # up 2 (24, 8) -> 5 depthwise convolutions.
    assert len(depthwise) == 5
    assert all(m.groups == m.in_channels == m.out_channels and m.kernel_size == (3, 3) for m in depthwise)
    # Weights by hand: a plain 3x3 block c_in -> c_out has 9 c_in c_out; the separable one 9 c_in + c_in c_out.
    blocks = [(8, 8), (8, 16), (16, 16), (24, 8), (8, 8)]
    saving = sum(9 * i * o - (9 * i + i * o) for i, o in blocks)
    def count(model):
        return sum(p.numel() for p in model.parameters())
    assert count(plain) - count(separable) == saving
    frames = torch.randn(1, 1, 32, 32)
    assert separable(frames).shape == (1, 2, 32, 32)


def test_unet_half_resolution_stem_keeps_the_frame_size():
    model = create_model("unet", base_channels=4, levels=3, stem_stride=2)
    assert model(torch.randn(1, 1, 64, 64)).shape == (1, 2, 64, 64)


def test_pcnn_classifies_patches_and_gradients_flow():
    model = create_model("pcnn", **TINY["pcnn"])
    logits = model(torch.randn(3, 1, 5, 5))
    assert logits.shape == (3, 2)
    logits.sum().backward()
    assert all(p.grad is not None for p in model.parameters())


def test_fcn8s_encoder_names_match_torchvision_vgg16():
    with torch.device("meta"):  # the full 134M-parameter network, without allocating it
        model = create_model("fcn8s")
    names = [name for name, _ in model.named_parameters() if name.startswith("features.")]
    assert names == TORCHVISION_VGG16_FEATURES
    shapes = dict(model.named_parameters())
    assert tuple(shapes["features.0.weight"].shape) == (64, 1, 3, 3)
    assert tuple(shapes["features.28.weight"].shape) == (512, 512, 3, 3)
    assert tuple(shapes["fc6.weight"].shape) == (4096, 512, 7, 7)
    assert tuple(shapes["fc7.weight"].shape) == (4096, 4096, 1, 1)


def test_fcn8s_decoder_starts_from_normal_002():
    torch.manual_seed(0)
    model = create_model("fcn8s", fc_channels=256)
    weights = torch.cat([m.weight.flatten() for m in model.decoder_modules()])
    assert abs(weights.std().item() - 0.02) < 0.002
    assert abs(weights.mean().item()) < 0.002


def _fake_vgg16_state(model, rng_seed=0):
    generator = torch.Generator().manual_seed(rng_seed)
    state = {}
    for name, value in model.state_dict().items():
        if name.startswith("features."):
            shape = list(value.shape)
            if name == "features.0.weight":
                shape[1] = 3
            state[name] = torch.randn(shape, generator=generator)
    fc = model.fc6.out_channels
    state["classifier.0.weight"] = torch.randn(fc, 512 * 49, generator=generator)
    state["classifier.0.bias"] = torch.randn(fc, generator=generator)
    state["classifier.3.weight"] = torch.randn(fc, fc, generator=generator)
    state["classifier.3.bias"] = torch.randn(fc, generator=generator)
    state["classifier.6.weight"] = torch.randn(1000, fc, generator=generator)
    return state


def test_pretrained_backbone_sums_rgb_filters_and_convolutionalizes_fc(tmp_path):
    model = create_model("fcn8s", fc_channels=8)
    state = _fake_vgg16_state(model)
    torch.save(state, tmp_path / "vgg16.pth")
    loaded = load_vgg16_backbone(model, tmp_path / "vgg16.pth")
    assert "features.0.weight" in loaded and "fc6.weight" in loaded
    assert torch.allclose(model.features[0].weight, state["features.0.weight"].sum(dim=1, keepdim=True))
    assert torch.equal(model.features[28].weight, state["features.28.weight"])
    assert torch.equal(model.fc6.weight.flatten(1), state["classifier.0.weight"])
    assert torch.equal(model.fc7.weight[:, :, 0, 0], state["classifier.3.weight"])


def test_pretrained_backbone_errors(tmp_path):
    model = create_model("fcn8s", fc_channels=8)
    with pytest.raises(FileNotFoundError):
        load_vgg16_backbone(model, tmp_path / "missing.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="not a readable torch state dict"):
        load_vgg16_backbone(model, tmp_path / "junk.pth")
    torch.save({"layer.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(InputError, match="torchvision vgg16 state dict"):
        load_vgg16_backbone(model, tmp_path / "other.pth")
    state = _fake_vgg16_state(model)
    del state["features.26.weight"]
    torch.save(state, tmp_path / "partial.pth")
    with pytest.raises(InputError, match="lacks 1 encoder tensors"):
        load_vgg16_backbone(model, tmp_path / "partial.pth")
    state = _fake_vgg16_state(model)
    state["features.2.weight"] = torch.zeros(64, 64, 1, 1)
    torch.save(state, tmp_path / "shape.pth")
    with pytest.raises(InputError, match="features.2.weight must have shape"):
        load_vgg16_backbone(model, tmp_path / "shape.pth")


def test_pcnn_sweep_equals_patches_one_by_one():
    torch.manual_seed(0)
    model = create_model("pcnn", **TINY["pcnn"]).eval()
    frames = torch.randn(2, 1, 7, 6)
    with torch.no_grad():
        swept = model.sweep_logits(frames, batch_size=5)  # batches that do not divide the map
        padded = torch.nn.functional.pad(frames, (2, 2, 2, 2))
        for index in range(2):
            for row in range(7):
                for col in range(6):
                    patch = padded[index:index + 1, :, row:row + 5, col:col + 5]
                    assert torch.allclose(swept[index, :, row, col], model(patch)[0], atol=1e-6)
    # the training-time patch extractor cuts the same patches
    batch_index, rows, cols = torch.tensor([1, 0]), torch.tensor([0, 6]), torch.tensor([5, 3])
    patches = extract_patches(frames, batch_index, rows, cols, 5)
    assert torch.equal(patches[0, 0], padded[1, 0, 0:5, 5:10])
    assert torch.equal(patches[1, 0], padded[0, 0, 6:11, 3:8])


def test_predict_logits_and_mask_accept_numpy_and_single_frames():
    torch.manual_seed(0)
    model = create_model("unet", **TINY["unet"])
    frames = np.random.default_rng(0).normal(size=(2, 1, 32, 32)).astype(np.float32)
    logits = predict_logits(model, frames)
    assert logits.shape == (2, 2, 32, 32) and logits.dtype == np.float32
    assert np.allclose(predict_logits(model, frames[1, 0]), logits[1], atol=1e-5)
    mask = predict_mask(model, frames)
    assert mask.dtype == bool and np.array_equal(mask, logits[:, 1] >= logits[:, 0])
    pcnn = create_model("pcnn", **TINY["pcnn"])
    assert predict_logits(pcnn, frames[:, :, :8, :8]).shape == (2, 2, 8, 8)
    with pytest.raises(InputError, match=r"network input must have shape \(B, 1, s, s\)"):
        predict_logits(model, frames[:, 0])


def test_logits_to_mask_threshold():
    logits = np.zeros((2, 1, 3), np.float32)
    logits[1, 0] = [-1.0, 0.0, 1.0]  # workpiece probabilities 0.27, 0.5, 0.73
    # A tie is background: the decision rule is argmax's (first maximum wins), as in training's metrics.
    assert logits_to_mask(logits).tolist() == [[False, False, True]]
    assert np.array_equal(logits_to_mask(logits), torch.from_numpy(logits).argmax(dim=0).numpy() == 1)
    assert logits_to_mask(logits, threshold=0.6).tolist() == [[False, False, True]]


def test_create_model_errors():
    with pytest.raises(InputError, match="unknown arch 'unet3'; choose from: fcn8s, pcnn, unet"):
        create_model("unet3")
    with pytest.raises(InputError, match="unknown hyperparameter 'width' for arch 'unet'; choose from"):
        create_model("unet", width=3)
    with pytest.raises(InputError, match="base_channels must be an integer"):
        create_model("unet", base_channels=2.5)
    with pytest.raises(InputError, match="separable must be true or false"):
        create_model("unet", separable="yes")
    with pytest.raises(InputError, match="patch size must be an odd integer"):
        create_model("pcnn", patch_size=4)
    assert model_hyper_defaults("pcnn") == {"patch_size": 17, "channels": 16}


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model = create_model("unet", **TINY["unet"])
    model.train()
    model(torch.randn(2, 1, 32, 32))  # moves the BatchNorm running statistics away from their defaults
    config = PreprocessConfig(pixel_size=0.002, pixel_size_rule="auto", frame_size=64, fill_kernel=7,
                              roi=(-0.1, 0.1, -0.2, 0.2))
    path = save_checkpoint(tmp_path / "model.pt", model, arch="unet", hyper=TINY["unet"], preprocess=config,
                           meta={"training": {"num_scans": 3}})
    loaded = load_checkpoint(path)
    assert loaded.arch == "unet" and loaded.preprocess == config
    assert loaded.hyper == {"base_channels": 4, "levels": 3, "separable": False, "stem_stride": 1}
    assert loaded.class_names == ("background", "workpiece")
    assert loaded.meta == {"training": {"num_scans": 3}} and not loaded.model.training
    frames = np.random.default_rng(1).normal(size=(1, 1, 32, 32)).astype(np.float32)
    assert np.array_equal(predict_logits(loaded.model, frames), predict_logits(model, frames))
    record = torch.load(path, weights_only=True)  # plain types only
    assert record["format"] == "binseg-checkpoint" and record["binseg_version"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="not a readable binseg checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(InputError, match="must be a binseg checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    model = create_model("unet", **TINY["unet"])
    path = save_checkpoint(tmp_path / "unet.pt", model, arch="unet", hyper=TINY["unet"],
                           preprocess=PreprocessConfig(frame_size=64))
    with pytest.raises(InputError, match="is a 'unet' checkpoint, not 'fcn8s'"):
        load_checkpoint(path, arch="fcn8s")
    # weights of one architecture under the name of another
    record = torch.load(path, weights_only=True)
    record["arch"], record["hyper"] = "pcnn", TINY["pcnn"]
    torch.save(record, tmp_path / "mislabelled.pt")
    with pytest.raises(InputError, match="claims arch 'pcnn' with hyperparameters .* but its weights belong to another"):
        load_checkpoint(tmp_path / "mislabelled.pt")
    record["arch"] = "segformer"
    torch.save(record, tmp_path / "unknown.pt")
    with pytest.raises(InputError, match="unknown arch 'segformer'"):
        load_checkpoint(tmp_path / "unknown.pt")
    record["arch"], record["format_version"] = "unet", 99
    torch.save(record, tmp_path / "future.pt")
    with pytest.raises(InputError, match="upgrade binseg"):
        load_checkpoint(tmp_path / "future.pt")


def test_onnx_export_matches_pytorch(tmp_path):
    pytest.importorskip("onnxruntime")
    from binseg.network.export import OnnxModel, export_onnx

    torch.manual_seed(0)
    model = create_model("unet", base_channels=4, levels=3, stem_stride=2)
    path = save_checkpoint(tmp_path / "m.pt", model, arch="unet", hyper=dict(base_channels=4, levels=3, stem_stride=2),
                           preprocess=PreprocessConfig(frame_size=64))
    loaded = load_checkpoint(path)
    onnx_path = export_onnx(loaded, tmp_path / "m.onnx")
    runner = OnnxModel(onnx_path)
    frames = np.random.default_rng(2).normal(size=(3, 1, 64, 64)).astype(np.float32)
    assert np.abs(runner.predict_logits(frames) - predict_logits(loaded.model, frames)).max() < 1e-4
    assert runner.preprocess == loaded.preprocess and runner.info["arch"] == "unet"
    # The frame axes are dynamic: a grown (non-square, too) frame runs and matches PyTorch.
    grown = np.random.default_rng(3).normal(size=(1, 1, 96, 128)).astype(np.float32)
    assert np.abs(runner.predict_logits(grown) - predict_logits(loaded.model, grown)).max() < 1e-4
    pcnn = create_model("pcnn", **TINY["pcnn"])
    pcnn_path = save_checkpoint(tmp_path / "p.pt", pcnn, arch="pcnn", hyper=TINY["pcnn"],
                                preprocess=PreprocessConfig(frame_size=64))
    with pytest.raises(InputError, match="cannot be exported"):
        export_onnx(load_checkpoint(pcnn_path), tmp_path / "p.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"nope")
    with pytest.raises(InputError, match="not a readable ONNX model"):
        OnnxModel(tmp_path / "bad.onnx")


def test_hyperparameter_ranges_and_parameter_bound(monkeypatch):
    from binseg.network import build

    with pytest.raises(InputError, match=r"hyperparameter levels of arch 'unet' must be in 1\.\.6, got 9"):
        create_model("unet", levels=9)
    with pytest.raises(InputError, match=r"hyperparameter base_channels of arch 'unet' must be in 1\.\.256, got -4"):
        create_model("unet", base_channels=-4)
    with pytest.raises(InputError, match="levels must be at most 5 with stem_stride 2"):
        create_model("unet", levels=6, stem_stride=2)
    with pytest.raises(InputError, match=r"dropout of arch 'fcn8s' must be in 0\.0\.\.0\.99"):
        create_model("fcn8s", fc_channels=8, dropout=1.0)
    # One level of 4 channels, by hand: stem 1*4*9 + BN 2*4, block 4*4*9 + BN 2*4, head 4*2 + 2 = 206.
    shapes = build.state_shapes("unet", base_channels=4, levels=1)
    assert shapes["stem.0.weight"] == (4, 1, 3, 3) and shapes["head.weight"] == (2, 4, 1, 1)
    assert sum(p.numel() for p in create_model("unet", base_channels=4, levels=1).parameters()) == 206
    monkeypatch.setattr(build, "MAX_PARAMETERS", 205)
    with pytest.raises(InputError, match="would have 206 parameters, more than the 205 binseg builds"):
        create_model("unet", base_channels=4, levels=1)


def test_a_checkpoint_claiming_a_huge_network_is_refused_before_building_it(tmp_path, monkeypatch):
    from binseg.network import build

    import functools

    devices = []
    build_unet = build.MODELS["unet"]

    @functools.wraps(build_unet)  # keeps the signature, which lists the hyperparameters
    def spy(**hyper):  # records where every network is built: only the meta device may see a refused one
        devices.append(torch.empty(0).device.type)
        return build_unet(**hyper)

    monkeypatch.setitem(build.MODELS, "unet", spy)
    small = create_model("unet", base_channels=4, levels=2)
    path = save_checkpoint(tmp_path / "small.pt", small, arch="unet", hyper=dict(base_channels=4, levels=2),
                           preprocess=PreprocessConfig(frame_size=64))
    record = torch.load(path, weights_only=True)
    devices.clear()
    for hyper, message in (({"base_channels": 2048}, "base_channels of arch 'unet' must be in 1..256"),
                           ({"base_channels": 256, "levels": 6}, "would have 2,011,988,738 parameters"),
                           ({"base_channels": 64, "levels": 2},
                            r"stem.0.weight has shape \(4, 1, 3, 3\), the hyperparameters give \(64, 1, 3, 3\)")):
        torch.save({**record, "hyper": hyper}, tmp_path / "claims.pt")
        with pytest.raises(InputError, match=message):
            load_checkpoint(tmp_path / "claims.pt")
    assert set(devices) == {"meta"}
    assert load_checkpoint(path).hyper["base_channels"] == 4 and devices[-1] == "cpu"


def test_damaged_checkpoint_records(tmp_path):
    model = create_model("unet", **TINY["unet"])
    path = save_checkpoint(tmp_path / "unet.pt", model, arch="unet", hyper=TINY["unet"],
                           preprocess=PreprocessConfig(frame_size=64))
    record = torch.load(path, weights_only=True)
    for change, message in (({"preprocess": None}, "has no preprocessing record"),
                            ({"preprocess": {"frame_size": "big"}}, "has a damaged preprocessing record"),
                            ({"preprocess": {"colour": 1}}, "damaged preprocessing record .*unknown preprocessing"),
                            ({"hyper": [1, 2]}, "must record its hyperparameters as a dict"),
                            ({"arch": ["unet"]}, "unknown arch"),
                            ({"format_version": "1"}, "integer format_version"),
                            ({"state_dict": {"stem.0.weight": [1.0]}}, "state_dict of tensors"),
                            ({"class_names": "ab"}, "must name its 2 classes"),
                            ({"meta": 3}, "meta data as a dict")):
        changed = dict(record, **change)
        if change.get("preprocess") is None and "preprocess" in change:
            del changed["preprocess"]
        torch.save(changed, tmp_path / "damaged.pt")
        with pytest.raises(InputError, match=message):
            load_checkpoint(tmp_path / "damaged.pt")


def test_onnx_metadata_must_be_binseg_json(tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from binseg.network.export import OnnxModel, export_onnx

    model = create_model("unet", **TINY["unet"])
    path = save_checkpoint(tmp_path / "m.pt", model, arch="unet", hyper=TINY["unet"],
                           preprocess=PreprocessConfig(frame_size=64))
    proto = onnx.load(export_onnx(load_checkpoint(path), tmp_path / "m.onnx"))
    for value, message in (("{not json", "has binseg metadata that is not JSON"),
                           ("[1, 2]", "as a JSON object, got list"),
                           ('{"arch": "unet"}', "carries no binseg preprocessing metadata"),
                           ('{"preprocess": {"pixel_size": -1}}', "has damaged preprocessing metadata")):
        proto.metadata_props[0].value = value
        onnx.save(proto, tmp_path / "edited.onnx")
        with pytest.raises(InputError, match=message):
            OnnxModel(tmp_path / "edited.onnx").preprocess


def test_fcn8s_base_channels_scales_every_vgg16_stage_and_refuses_imagenet_weights(tmp_path):
    from binseg.network.fcn8s import VGG16_LAYERS

    narrow = create_model("fcn8s", fc_channels=8, base_channels=8)
    widths = [m.out_channels for m in narrow.features if isinstance(m, torch.nn.Conv2d)]
    assert widths == [item // 8 for item in VGG16_LAYERS if item != "M"]  # 8, 8, 16, 16, 32 x3, 64 x6
    assert narrow(torch.zeros(1, 1, 64, 64)).shape == (1, 2, 64, 64)
    full = create_model("fcn8s", fc_channels=8)
    torch.save(_fake_vgg16_state(full), tmp_path / "vgg16.pth")
    with pytest.raises(InputError, match="full-width VGG16, but this FCN-8s has base_channels=8"):
        load_vgg16_backbone(narrow, tmp_path / "vgg16.pth")
