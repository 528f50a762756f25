"""Files binseg reads but did not write are data, never code: planted pickles in a run folder must not run."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from binseg._checks import InputError  # noqa: E402
from binseg.config import PreprocessConfig  # noqa: E402
from binseg.io.layout import Scan, write_dataset_info, write_scan  # noqa: E402
from binseg.synthetic import make_toy_scene  # noqa: E402

torch.set_num_threads(2)
PREPROCESS = PreprocessConfig(frame_size=64, pixel_size_rule="fixed")
TINY = dict(hyper={"base_channels": 4, "levels": 2}, epochs=1, batch_size=3, learning_rate=1e-3, progress=False,
            augment=False, context=False)


class _Planted:
    """Unpickling this creates the marker file: the stand-in for any code a hostile file would run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def plant_pickle(path, marker):
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {"model.x": _Planted(marker)}, "epoch": 0}, path)
    return path


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("security") / "data"
    write_dataset_info(folder, {"name": "data", "source": "sim"})
    for index in range(6):
        cloud = make_toy_scene(seed=index, bin_size=(0.06, 0.06), wall_height=0.02, wall_thickness=0.003,
                               num_parts=3, part_size=(0.016, 0.01), dropout=0.1)
        write_scan(folder, index, Scan(points=cloud.points, labels=cloud.labels, meta={"label_source": "sim"}))
    return folder


def test_the_planted_pickle_would_run_without_weights_only(tmp_path):
    # The control: the file is a real attack, so the tests below that find no marker mean something.
    marker = tmp_path / "ran"
    plant_pickle(tmp_path / "evil.ckpt", marker)
    torch.load(tmp_path / "evil.ckpt", weights_only=False)
    assert marker.exists()


def test_a_planted_last_ckpt_is_refused_on_resume(toy_data, tmp_path):
    from binseg.training import train

    marker = tmp_path / "ran"
    plant_pickle(tmp_path / "run" / "checkpoints" / "last.ckpt", marker)
    with pytest.raises(InputError, match="Lightning checkpoint .*last.ckpt is not a readable torch file") as error:
        train(data=[toy_data], out=tmp_path / "run", preprocess=PREPROCESS, cache_dir=tmp_path / "c", resume=True,
              **TINY)
    assert "weights_only" not in str(error.value) and "never loads" in str(error.value)
    assert not marker.exists()
    assert not (tmp_path / "run" / "best.pt").exists()


def test_a_planted_best_ckpt_is_never_run(toy_data, tmp_path):
    from binseg.network.checkpoint import load_checkpoint
    from binseg.training import train

    run = tmp_path / "run"
    train(data=[toy_data], out=run, preprocess=PREPROCESS, cache_dir=tmp_path / "c", **TINY)
    marker = tmp_path / "ran"
    plant_pickle(run / "checkpoints" / "best.ckpt", marker)
    # Resuming restores ModelCheckpoint's state, which names best.ckpt; a best score of -1 (no cross-entropy is
    # that low) keeps the extra epoch from replacing it, so the export must read the planted file.
    last = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    (state,) = [v for k, v in last["callbacks"].items() if "ModelCheckpoint" in k and "val_loss" in k]  # the best's
    state["best_model_score"] = state["kth_value"] = torch.tensor(-1.0)
    state["best_k_models"] = {path: torch.tensor(-1.0) for path in state["best_k_models"]}
    torch.save(last, run / "checkpoints" / "last.ckpt")
    with pytest.raises(InputError, match="best.ckpt is not a readable torch file") as error:
        train(data=[toy_data], out=run, preprocess=PREPROCESS, cache_dir=tmp_path / "c", resume=True,
              **{**TINY, "epochs": 2})
    assert "weights_only" not in str(error.value)
    assert not marker.exists()
    assert load_checkpoint(run / "best.pt").meta["epoch"] == 0  # the first run's export is left as it was


def test_a_planted_model_or_backbone_is_refused_in_our_words(tmp_path, capsys):
    from binseg.cli import main
    from binseg.network.build import create_model
    from binseg.network.checkpoint import load_checkpoint
    from binseg.network.fcn8s import load_vgg16_backbone

    marker = tmp_path / "ran"
    evil = plant_pickle(tmp_path / "best.pt", marker)
    with pytest.raises(InputError, match="model .*best.pt is not a readable binseg checkpoint .*never loads") as error:
        load_checkpoint(evil)
    with pytest.raises(InputError, match="pretrained backbone .* is not a readable torch state dict") as backbone:
        load_vgg16_backbone(create_model("fcn8s", fc_channels=8), evil)
    assert main(["export", str(evil), "--onnx", str(tmp_path / "m.onnx")]) == 2
    printed = capsys.readouterr().err
    for message in (str(error.value), str(backbone.value), printed):
        # torch's own text advises re-running with weights_only=False, which would run the file
        assert "weights_only" not in message and "False" not in message and "trust" not in message
    assert printed.count("\n") == 1 and "Traceback" not in printed
    assert not marker.exists() and not (tmp_path / "m.onnx").exists()


def test_damaged_torch_files_name_the_file_and_the_fix(tmp_path):
    from binseg.network.checkpoint import load_checkpoint

    good = tmp_path / "good.pt"
    torch.save({"format": "binseg-checkpoint"}, good)
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(InputError, match=r"cut.pt is not a readable binseg checkpoint \(damaged or not a torch "
                                         r"file: .*\); pass the best.pt written by `binseg train`"):
        load_checkpoint(tmp_path / "cut.pt")


def test_a_planted_ckpt_in_a_new_run_folder_is_refused_with_the_folder(toy_data, tmp_path):
    from binseg.training import train

    marker = tmp_path / "ran"
    for name in ("best.ckpt", "last.ckpt"):
        run = tmp_path / name
        plant_pickle(run / "checkpoints" / name, marker)
        with pytest.raises(InputError, match="already holds files .*pass --resume .*or a new --out folder"):
            train(data=[toy_data], out=run, preprocess=PREPROCESS, cache_dir=tmp_path / "c", **TINY)
    assert not marker.exists() and not (tmp_path / "c").exists()
