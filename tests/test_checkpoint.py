import json

import pytest
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, __version__, polar
from mapdiffusion.checkpoint import FORMAT_VERSION, read_metadata


@pytest.mark.parametrize("kind", ["unet1d", "transformer"])
def test_save_load_round_trip_is_bit_identical(tmp_path, kind):
    torch.manual_seed(0)
    model = MapDiffusion(
        MapDiffusionConfig(
            codec=polar(), denoiser=DenoiserConfig(kind=kind, hidden_dim=16, depth=1), t_trunc=7
        )
    )
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    path = tmp_path / "model.safetensors"
    model.save(path)
    clone = MapDiffusion.load(path)
    assert clone.config == model.config
    for (k, a), (_, b) in zip(model.state_dict().items(), clone.state_dict().items()):
        assert torch.equal(a, b), k
    x = torch.rand(2, 3, 10, 3)
    kw = dict(num_steps=3, start="noised")
    a = model.refine(x, generator=torch.Generator().manual_seed(1), **kw).refined
    b = clone.refine(x, generator=torch.Generator().manual_seed(1), **kw).refined
    assert torch.equal(a, b)


def test_metadata_holds_config_and_versions(tmp_path):
    model = MapDiffusion(MapDiffusionConfig(denoiser=DenoiserConfig(hidden_dim=16, depth=1)))
    path = tmp_path / "m.safetensors"
    model.save(path)
    meta = read_metadata(path)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["library_version"] == __version__
    assert MapDiffusionConfig.from_dict(meta["config"]) == model.config
    json.dumps(meta["config"])


def test_newer_format_is_refused(tmp_path):
    from safetensors.torch import load_file, save_file

    model = MapDiffusion(MapDiffusionConfig(denoiser=DenoiserConfig(hidden_dim=16, depth=1)))
    path = tmp_path / "m.safetensors"
    model.save(path)
    meta = read_metadata(path)
    meta.update(
        format="mapdiffusion", format_version=str(FORMAT_VERSION + 1), config=json.dumps(meta["config"])
    )
    save_file(load_file(str(path)), str(path), metadata={k: str(v) for k, v in meta.items()})
    with pytest.raises(ValueError, match="newer than this library"):
        MapDiffusion.load(path)


def test_foreign_file_is_refused(tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(1)}, str(path))
    with pytest.raises(ValueError, match="not a mapdiffusion checkpoint"):
        MapDiffusion.load(path)


def test_a_checkpoint_whose_layers_changed_shape_is_refused_by_name(tmp_path):
    from safetensors.torch import load_file, save_file

    from mapdiffusion import TrustConfig, cartesian

    cfg = MapDiffusionConfig(
        codec=cartesian(), denoiser=DenoiserConfig(hidden_dim=16, depth=1), trust=TrustConfig(scene_gate=True)
    )
    path = tmp_path / "m.safetensors"
    MapDiffusion(cfg).save(path)
    meta = read_metadata(path)
    state = load_file(str(path))
    key = "scene_gate.members.0.0.weight"
    # a gate that read 11 features, as before the directional ones
    state[key] = state[key][:, :11].contiguous()
    meta.update(library_version="0.0.9", config=json.dumps(meta["config"]), extra=json.dumps(meta["extra"]))
    save_file(state, str(path), metadata={k: str(v) for k, v in meta.items()})
    with pytest.raises(
        ValueError, match=r"mapdiffusion 0\.0\.9.*scene_gate\.members\.0\.0\.weight \(32, 11\)"
    ):
        MapDiffusion.load(path)
