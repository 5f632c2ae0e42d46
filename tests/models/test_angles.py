"""Tests of the angle helpers."""

from __future__ import annotations

import math

import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.models.angles import angle_between_2d_vectors, wrap_angle


def test_wrap_angle_range_and_pi():
    a = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi / 2, -3 * math.pi / 2, 7.0])
    w = wrap_angle(a)
    torch.testing.assert_close(w[:5], torch.tensor([0.0, -math.pi, -math.pi, -math.pi / 2, math.pi / 2]))
    assert ((w >= -math.pi) & (w < math.pi)).all()


@given(st.floats(-50, 50))
def test_wrap_angle_preserves_direction(a):
    w = wrap_angle(torch.tensor(a, dtype=torch.float64))
    assert -math.pi <= float(w) < math.pi
    assert abs(math.cos(float(w)) - math.cos(a)) < 1e-9 and abs(math.sin(float(w)) - math.sin(a)) < 1e-9


def test_angle_between_2d_vectors_signs():
    ctr = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 0.0]])
    nbr = torch.tensor([[0.0, 3.0], [1.0, 0.0], [-1.0, 0.0]])
    torch.testing.assert_close(
        angle_between_2d_vectors(ctr, nbr), torch.tensor([math.pi / 2, -math.pi / 2, math.pi])
    )


@given(st.floats(-3.1, 3.1), st.floats(-3.1, 3.1), st.floats(0.1, 10))
def test_angle_between_matches_heading_difference(a, b, scale):
    ctr = torch.tensor([math.cos(a), math.sin(a)], dtype=torch.float64)
    nbr = scale * torch.tensor([math.cos(b), math.sin(b)], dtype=torch.float64)
    got = float(angle_between_2d_vectors(ctr, nbr))
    want = float(wrap_angle(torch.tensor(b - a, dtype=torch.float64)))
    assert abs(math.sin(got - want)) < 1e-9 and math.cos(got - want) > 0
