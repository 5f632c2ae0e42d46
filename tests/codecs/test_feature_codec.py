import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.codecs import FeatureCodec, cartesian, codec_from_dict, polar, vectornet, wrap_angle

finite = st.floats(-1e3, 1e3, allow_nan=False)
angles = st.one_of(st.floats(-math.pi, math.pi), st.sampled_from([math.pi, -math.pi, 0.0, math.pi - 1e-7]))


def _t(values):
    return torch.tensor(values, dtype=torch.float64)


@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=20))
def test_cartesian_round_trip(points):
    codec = cartesian()
    x = _t(points)
    z = codec.encode(x)
    assert z.shape == x.shape
    torch.testing.assert_close(codec.decode(z, like=x), x, rtol=1e-12, atol=1e-9)


@given(st.lists(st.tuples(st.floats(0, 200), angles, angles), min_size=1, max_size=20))
def test_polar_round_trip_wraps_angles_to_minus_pi_pi(rows):
    codec = polar()
    x = _t(rows)
    z = codec.encode(x)
    assert z.shape == (len(rows), 5)
    back = codec.decode(z, like=x)
    torch.testing.assert_close(back[:, 0], x[:, 0], rtol=1e-12, atol=1e-9)
    # angles come back equal modulo 2π: compare on the circle
    diff = wrap_angle(back[:, 1:] - x[:, 1:])
    assert diff.abs().max() < 1e-9


def test_angle_wrap_is_explicit_at_plus_minus_pi():
    codec = polar()
    x = _t([[1.0, math.pi, -math.pi], [1.0, -math.pi, math.pi]])
    back = codec.decode(codec.encode(x), like=x)
    assert ((back[:, 1:] >= -math.pi) & (back[:, 1:] <= math.pi)).all()
    # ±π encode to the same latent: the codec sees one angle, not two far-apart numbers
    torch.testing.assert_close(codec.encode(x)[0], codec.encode(x)[1])
    # a small latent move across the wrap stays small in physical units
    z = codec.encode(_t([[1.0, math.pi - 0.01, 0.0]]))
    z_moved = codec.encode(_t([[1.0, -math.pi + 0.01, 0.0]]))
    moved = codec.apply_refinement(_t([[1.0, math.pi - 0.01, 0.0]]), z, z_moved)
    assert abs(float(moved[0, 1]) - (-math.pi + 0.01)) < 1e-9


@given(
    st.lists(
        st.tuples(finite, finite, finite, finite, st.integers(0, 5), st.integers(0, 100)),
        min_size=1,
        max_size=10,
    )
)
def test_vectornet_round_trip_carries_attributes(rows):
    codec = vectornet(num_attributes=2)
    x = _t(rows)
    z = codec.encode(x)
    assert z.shape == (len(rows), 4)
    z_perturbed = z + 0.1
    out = codec.decode(z_perturbed, like=x)
    assert torch.equal(out[:, 4:], x[:, 4:]), "attributes and polyline ids must be carried untouched"
    torch.testing.assert_close(codec.decode(z, like=x), x, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("codec", [cartesian(), polar(), vectornet(3)])
def test_unchanged_latent_returns_the_input_bit_for_bit(codec):
    x = torch.randn(7, codec.input_dim) * 10
    if codec.name == "polar":
        x[:, 0] = x[:, 0].abs()
        x[:, 1:3] = wrap_angle(x[:, 1:3])
    z = codec.encode(x)
    assert torch.equal(codec.apply_refinement(x, z, z.clone()), x)


def test_distance_is_projected_onto_nonnegative_values():
    codec = polar()
    x = _t([[0.1, 0.0, 0.0]])
    z = codec.encode(x)
    z[:, 0] = -1.0
    assert float(codec.decode(z, like=x)[0, 0]) == 0.0


def test_config_round_trip_and_bad_configs():
    codec = polar(extra_scales=(5.0,))
    assert codec_from_dict(codec.to_dict()) == codec
    with pytest.raises(ValueError, match="scale"):
        FeatureCodec(input_dim=2, scale=(1.0,))
    with pytest.raises(ValueError, match="overlap"):
        FeatureCodec(input_dim=3, scale=(1.0,), angle_dims=(1,), carry_dims=(1, 2))
    with pytest.raises(ValueError, match="positive"):
        FeatureCodec(input_dim=1, scale=(0.0,))
