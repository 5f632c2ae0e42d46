"""Bad input raises an error that names the argument and the expected shape; one test per case."""

import pytest
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig


@pytest.fixture(scope="module")
def model():
    return MapDiffusion(
        MapDiffusionConfig(denoiser=DenoiserConfig(hidden_dim=16, depth=1, cond_dim=3), t_trunc=10)
    )


def x(*shape):
    return torch.zeros(*shape)


def test_wrong_rank(model):
    with pytest.raises(ValueError, match=r"online must have shape \(B, N, P, D=2\).*rank 3"):
        model.refine(x(4, 20, 2))


def test_wrong_feature_dim(model):
    with pytest.raises(ValueError, match=r"online must have shape \(B, N, P, D=2\)"):
        model.refine(x(1, 4, 20, 3))


def test_not_a_tensor(model):
    with pytest.raises(TypeError, match="online must be a torch.Tensor"):
        model.refine([[0.0, 0.0]])


def test_integer_dtype(model):
    with pytest.raises(TypeError, match="floating-point"):
        model.refine(torch.zeros(1, 4, 20, 2, dtype=torch.long))


def test_element_mask_shape_mismatch(model):
    with pytest.raises(ValueError, match=r"element_mask must have shape \(B, N\) = \(1, 4\)"):
        model.refine(x(1, 4, 20, 2), element_mask=torch.ones(1, 5, dtype=torch.bool))


def test_point_mask_shape_mismatch(model):
    with pytest.raises(ValueError, match=r"point_mask must have shape \(B, N, P\)"):
        model.refine(x(1, 4, 20, 2), point_mask=torch.ones(1, 4, 19, dtype=torch.bool))


def test_mask_dtype(model):
    with pytest.raises(TypeError, match="element_mask must have dtype torch.bool"):
        model.refine(x(1, 4, 20, 2), element_mask=torch.ones(1, 4))


def test_nan(model):
    bad = x(1, 4, 20, 2)
    bad[0, 2, 5, 1] = float("nan")
    with pytest.raises(
        ValueError, match=r"online holds NaN or inf at valid entries, first at index \(0, 2, 5, 1\)"
    ):
        model.refine(bad)


def test_inf(model):
    bad = x(1, 4, 20, 2)
    bad[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="online holds NaN or inf"):
        model.loss(bad)


def test_nan_in_target(model):
    target = x(1, 4, 20, 2)
    target[0, 1, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="target holds NaN or inf"):
        model.loss(x(1, 4, 20, 2), target)


def test_target_shape_mismatch(model):
    with pytest.raises(ValueError, match="target must have the shape of online"):
        model.loss(x(1, 4, 20, 2), x(1, 3, 20, 2))


def test_dtype_mismatch_with_model(model):
    with pytest.raises(TypeError, match="online is torch.float64 .* model is torch.float32"):
        model.refine(torch.zeros(1, 4, 20, 2, dtype=torch.float64))


def test_dtype_mismatch_between_online_and_target(model):
    with pytest.raises(TypeError, match="target has dtype torch.float64 but online has torch.float32"):
        model.loss(x(1, 4, 20, 2), torch.zeros(1, 4, 20, 2, dtype=torch.float64))


def test_device_mismatch(model):
    with pytest.raises(ValueError, match="element_mask is on meta but the map is on cpu"):
        model.refine(x(1, 4, 20, 2), element_mask=torch.ones(1, 4, dtype=torch.bool, device="meta"))


def test_condition_shape(model):
    with pytest.raises(ValueError, match=r"cond must have shape \(B=1, M, C=3\)"):
        model.refine(x(1, 4, 20, 2), cond=x(1, 5, 4))


def test_condition_nan(model):
    cond = x(1, 5, 3)
    cond[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="cond holds NaN"):
        model.refine(x(1, 4, 20, 2), cond=cond)


def test_single_point_elements_are_refused(model):
    with pytest.raises(
        ValueError, match="P >= 2 points per element, got P=1 .a single point has no direction"
    ):
        model.refine(x(1, 4, 1, 2))


def test_zero_elements_give_an_empty_result(model):
    out = model.refine(x(2, 0, 20, 2), num_steps=2)
    assert out.refined.shape == (2, 0, 20, 2)
    assert model.sample(x(2, 0, 20, 2), num_samples=3).samples.shape == (3, 2, 0, 20, 2)
    assert float(model.loss(x(2, 0, 20, 2))) == 0.0


def test_bad_num_steps(model):
    with pytest.raises(ValueError, match=r"num_steps must be an integer in \[1, t_trunc=10\]"):
        model.refine(x(1, 4, 20, 2), num_steps=11)


def test_bad_start(model):
    with pytest.raises(ValueError, match="start must be"):
        model.refine(x(1, 4, 20, 2), start="pure-noise")


def test_config_latent_dim_mismatch():
    with pytest.raises(ValueError, match="latent_dim=3 does not match the codec's latent_dim=2"):
        MapDiffusionConfig(denoiser=DenoiserConfig(latent_dim=3))


def test_zero_elements_still_backpropagate(model):
    loss = model.loss(x(2, 0, 20, 2))
    loss.backward()
    assert float(loss) == 0.0
