"""Training (extra: lightning): train(data=..., out=..., preprocess=..., **options) -> best checkpoint path.
Lightning is imported only when train() runs."""

from __future__ import annotations


def train(**kwargs):
    """See binseg.training.loop.train."""
    from binseg.training.loop import train as _train

    return _train(**kwargs)


__all__ = ["train"]
