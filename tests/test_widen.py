"""A U-Net grown to more channels (binseg.network.widen): the same logits as the network it grew from, copies
that part ways under training, and `train --init-from` with more --base-channels."""

from __future__ import annotations

import numpy as np
import pytest

from binseg._checks import InputError

torch = pytest.importorskip("torch")

from binseg.network.unet import build_unet  # noqa: E402
from binseg.network.widen import channel_map, widen_unet  # noqa: E402


def _trained_looking(base: int, levels: int, in_channels: int = 2):
    """A U-Net whose BatchNorm layers hold stats and affine weights away from their identity start, so that a
    copy taking the wrong channel's norm would show."""
    torch.manual_seed(3)
    net = build_unet(base_channels=base, levels=levels, in_channels=in_channels)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-1, 1)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.5, 0.5)
    return net


def test_channel_map_takes_every_old_channel_then_goes_round_again():
    assert channel_map(4, 4).tolist() == [0, 1, 2, 3]
    assert channel_map(4, 6).tolist() == [0, 1, 2, 3, 0, 1]
    assert channel_map(2, 6).tolist() == [0, 1, 0, 1, 0, 1]


@pytest.mark.parametrize("base,levels", [(6, 3), (8, 3), (12, 2)])
def test_the_wider_network_gives_the_narrower_ones_logits_in_eval_and_in_training(base, levels):
    narrow = _trained_looking(4, levels)
    wide = build_unet(base_channels=base, levels=levels, in_channels=2)
    wide.load_state_dict(widen_unet(narrow.state_dict(), old_hyper={"base_channels": 4, "levels": levels},
                                    base_channels=base))
    x = torch.randn(3, 2, 32, 32)
    for mode in ("eval", "train"):  # train: BatchNorm's batch statistics, equal for a channel and its copies
        getattr(narrow, mode)(), getattr(wide, mode)()
        with torch.no_grad():
            expected, got = narrow(x), wide(x)
        assert got.shape == expected.shape == (3, 2, 32, 32)
        assert torch.allclose(got, expected, atol=1e-5), (mode, (got - expected).abs().max())
    # Widened to its own width, a network is itself (every share is one).
    same = widen_unet(narrow.state_dict(), old_hyper={"base_channels": 4, "levels": levels}, base_channels=4)
    assert all(torch.equal(same[name], tensor) for name, tensor in narrow.state_dict().items())


def test_copies_share_an_old_weight_unequally_and_part_ways_after_one_step():
    narrow = _trained_looking(4, 2)
    state = widen_unet(narrow.state_dict(), old_hyper={"base_channels": 4, "levels": 2}, base_channels=8)
    # down.0.1 reads stem's 8 channels, copies k and k + 4 of old channel k: their shares sum to the old weight.
    wide_weight, old_weight = state["down.0.1.0.weight"], narrow.state_dict()["down.0.1.0.weight"]
    shares = wide_weight[:, :4] + wide_weight[:, 4:]
    assert torch.allclose(shares, old_weight[channel_map(4, 8)], atol=1e-6)
    assert not torch.allclose(wide_weight[:, :4], wide_weight[:, 4:])
    # The copies' own incoming weights start equal; one SGD step moves them apart, since the weights they feed
    # differ. Equal halves would keep them copies for ever.
    wide = build_unet(base_channels=8, levels=2, in_channels=2)
    wide.load_state_dict(state)
    stem = wide.stem[0].weight
    assert torch.equal(stem[:4], stem[4:])
    optimizer = torch.optim.SGD(wide.parameters(), lr=0.1)
    wide(torch.randn(2, 2, 16, 16)).square().mean().backward()
    optimizer.step()
    assert (stem[:4] - stem[4:]).abs().max() > 1e-6


def test_narrowing_and_separable_networks_are_refused():
    state = build_unet(base_channels=8, levels=2).state_dict()
    with pytest.raises(InputError, match="cannot be narrowed to 4"):
        widen_unet(state, old_hyper={"base_channels": 8, "levels": 2}, base_channels=4)
    with pytest.raises(InputError, match="separable"):
        widen_unet(state, old_hyper={"base_channels": 8, "levels": 2, "separable": True}, base_channels=16)


def test_train_init_from_a_narrower_unet_widens_it_and_refuses_other_changes(tmp_path):
    pytest.importorskip("lightning")
    from test_training import write_toy_dataset

    from binseg.config import PreprocessConfig
    from binseg.network.checkpoint import load_checkpoint, save_checkpoint
    from binseg.training import train

    folder = write_toy_dataset(tmp_path / "toy", 4)
    preprocess = PreprocessConfig(frame_size=64, pixel_size_rule="fixed", height_input="relative")
    narrow_hyper = {"base_channels": 4, "levels": 2}
    start = _trained_looking(4, 2, in_channels=1).eval()
    save_checkpoint(tmp_path / "start.pt", start, arch="unet", hyper=narrow_hyper, preprocess=preprocess)
    options = dict(data=[folder], cache_dir=tmp_path / "cache", progress=False, epochs=1, batch_size=2,
                   augment=False, context=False, init_from=tmp_path / "start.pt", preprocess=preprocess)
    # A learning rate of ~0 keeps the start: the widened model computes what the narrow one did.
    best = train(out=tmp_path / "wide", learning_rate=1e-12, hyper={"base_channels": 8, "levels": 2}, **options)
    wide = load_checkpoint(best)
    assert wide.hyper["base_channels"] == 8 and wide.model.stem[0].out_channels == 8
    # The epoch moved BatchNorm's running statistics (whatever the learning rate): put back the start's, copied.
    copied = widen_unet(start.state_dict(), old_hyper=narrow_hyper, base_channels=8)
    wide.model.load_state_dict({name: copied[name] if "running" in name else tensor
                                for name, tensor in wide.model.state_dict().items()})
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(1, 1, 64, 64)).astype(np.float32))
    wide.model.eval()
    with torch.no_grad():
        assert torch.allclose(wide.model(x), start(x), atol=1e-4)
    with pytest.raises(InputError, match="only more --base-channels for a U-Net"):
        train(out=tmp_path / "levels", learning_rate=1e-3, hyper={"base_channels": 8, "levels": 3}, **options)
    with pytest.raises(InputError, match="only more --base-channels for a U-Net"):
        train(out=tmp_path / "narrower", learning_rate=1e-3, hyper={"base_channels": 2, "levels": 2}, **options)
