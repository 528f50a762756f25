"""The network's default thread policy (#14, latency under load): half the available cores, at least one,
applied per call by Segmenter without touching the caller's torch setting."""

from __future__ import annotations

import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from binseg import segment  # noqa: E402
from height_rule import box_scene, save_height_rule_checkpoint  # noqa: E402


@pytest.mark.parametrize("cores, expected", [(1, 1), (2, 1), (3, 1), (4, 2), (16, 8), (64, 32)])
def test_default_is_half_the_available_cores_at_least_one(monkeypatch, cores, expected):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(100, 100 + cores)), raising=False)
    assert segment.available_cores() == cores
    assert segment.default_num_threads() == expected


def test_a_call_runs_on_the_default_threads_and_restores_the_callers(tmp_path, monkeypatch):
    from binseg.network import predict

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5}, raising=False)  # -> 3 threads
    seen = []
    real = predict.predict_logits

    def spy(model, batch):
        seen.append(torch.get_num_threads())
        return real(model, batch)

    monkeypatch.setattr(predict, "predict_logits", spy)
    model = save_height_rule_checkpoint(tmp_path / "rule.pt")
    scene = box_scene()
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        default = segment.Segmenter.load(model, backend="torch")
        explicit = segment.Segmenter.load(model, backend="torch", num_threads=1)
        assert np.array_equal(default(scene.points), scene.labels)
        assert np.array_equal(explicit(scene.points), scene.labels)
        assert seen == [3, 1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
