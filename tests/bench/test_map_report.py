"""The oracle-keep diagnostic of the map benchmark."""

import numpy as np
import pytest

from mapdiffusion.bench.map_report import oracle_keep, score


def _maps(seed=0, b=3, n=5, extra=2, p=6):
    rng = np.random.default_rng(seed)
    gt = rng.normal(size=(b, n, p, 2)) * 10
    online = np.concatenate([gt, rng.normal(size=(b, extra, p, 2))], 1) + rng.normal(
        size=(b, n + extra, p, 2)
    )
    pred = np.concatenate([gt, rng.normal(size=(b, extra, p, 2))], 1) + rng.normal(size=(b, n + extra, p, 2))
    joint = rng.random((b, n)) < 0.8
    return pred, online, gt, joint


def test_oracle_keep_takes_per_element_the_nearer_of_the_two():
    pred, online, gt, joint = _maps()
    out = oracle_keep(pred, online, gt, joint)
    n = gt.shape[1]
    e = lambda x: np.linalg.norm(x[:, :n] - gt, axis=-1).mean(-1)  # noqa: E731
    kept = joint & (e(online) < e(pred))
    assert kept.any() and (joint & ~kept).any()  # the draw exercises both outcomes
    assert np.array_equal(out[:, :n][kept], online[:, :n][kept])
    assert np.array_equal(out[:, :n][~kept], pred[:, :n][~kept])  # the other elements and slots: pred
    assert np.array_equal(out[:, n:], pred[:, n:])
    assert np.all(e(out)[joint] <= np.minimum(e(pred), e(online))[joint])


def test_oracle_keep_scores_no_worse_than_either_map():
    pred, online, gt, joint = _maps(seed=1)
    b, n, p, _ = gt.shape
    args = (gt, np.ones((b, n), bool), joint, np.ones(pred.shape[:2], bool), np.zeros(pred.shape[:2], int))
    l2 = lambda x: score(x, *args, np.zeros((b, n), int), with_ap=False)["l2_m"]  # noqa: E731
    assert l2(oracle_keep(pred, online, gt, joint)) <= min(l2(pred), l2(online))


def test_oracle_keep_names_the_shapes_it_expects():
    pred, online, gt, joint = _maps()
    with pytest.raises(ValueError, match="pred and online"):
        oracle_keep(pred, online[:, :-1], gt, joint)
    with pytest.raises(ValueError, match="joint"):
        oracle_keep(pred, online, gt, joint[:, :-1])
