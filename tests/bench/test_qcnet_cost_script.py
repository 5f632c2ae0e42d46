"""``benchmarks/qcnet_cost.py --quality map``: a finished run is reused only for its own config,
and the table puts each default against the old one in seed spreads."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from mapdiffusion.bench import map_bench as mb
from mapdiffusion.bench.map_methods import LearnedMethod

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "qcnet_cost.py"


@pytest.fixture(scope="module")
def qcnet_cost():
    spec = importlib.util.spec_from_file_location("qcnet_cost", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def config(seed=0, tangent=0.0):
    method = LearnedMethod("unet1d", "unet1d", tangent_weight=tangent)
    return replace(mb.BenchConfig(), methods=(method,), hidden_dim=16, depth=1, seed=seed)


def test_a_finished_run_is_reused_only_for_the_same_config(qcnet_cost, tmp_path):
    stored = json.loads(json.dumps(asdict(config())))
    del stored["methods"][0]["tangent_weight"]  # written before the field: its default fills in
    (tmp_path / "results.json").write_text(json.dumps({"config": stored, "rows": []}))
    assert qcnet_cost._finished(tmp_path, config()) is not None
    assert qcnet_cost._finished(tmp_path, config(seed=1)) is None
    assert qcnet_cost._finished(tmp_path, config(tangent=1.0)) is None
    assert qcnet_cost._finished(tmp_path / "absent", config()) is None


def row(method, l2, severity=1.0, component="all"):
    return dict(method=method, severity=severity, component=component, l2_m=l2, chamfer_m=l2, heading_deg=l2)


def test_the_table_gives_seed_means_and_the_distance_in_seed_spreads(qcnet_cost):
    results = {
        "old": {
            "method": "transformer",
            "runs": {
                0: [row("identity", 2.0), row("transformer", 1.0)],
                1: [row("identity", 2.0), row("transformer", 1.2)],
            },
        },
        "new": {"method": "unet1d", "runs": {0: [row("unet1d", 1.3)], 1: [row("unet1d", 1.5)]}},
    }
    lines = qcnet_cost.map_quality_table(results).splitlines()
    l2 = next(line for line in lines if "| l2_m |" in line)
    # old 1.1 ± 0.1, new 1.4 ± 0.1: 0.3 apart, sqrt(0.02) = 0.141 combined, +2.1 spreads
    assert l2 == "| 1 all | l2_m | 2.000 ± 0.000 | 1.100 ± 0.100 | 1.400 ± 0.100 | +2.1 |"


def test_each_refiner_trains_with_its_own_tangent_weight_and_share_of_deterministic_starts(
    qcnet_cost, tmp_path, monkeypatch
):
    """``+start`` refiners train with the adapter's share of deterministic starts, ``default`` also
    has the cart default's smoothing step; the others keep bench-map's share and no step."""
    from mapdiffusion.adapters.qcnet_stages import CART_SMOOTHING, TRAINING_DEFAULTS

    seen = {}

    def run(root, folder, cfg):
        seen[folder.name] = cfg
        folder.mkdir(parents=True)
        return {"rows": []}

    monkeypatch.setattr(mb, "run", run)
    names = ("new", "new+tangent+start", "default")
    qcnet_cost.run_map_quality(tmp_path, tmp_path, seeds=(0,), names=names)
    assert set(seen) == {"old_seed0", "new_seed0", "new+tangent+start_seed0", "default_seed0"}
    cart = TRAINING_DEFAULTS["cart"]
    start = seen["new+tangent+start_seed0"]
    assert (
        start.deterministic_fraction
        == cart["deterministic_fraction"]
        != mb.BenchConfig().deterministic_fraction
    )
    assert (start.methods[0].tangent_weight, start.methods[0].smoothing) == (1.0, 0.0)
    default = seen["default_seed0"]
    assert default.deterministic_fraction == cart["deterministic_fraction"]
    assert (default.methods[0].tangent_weight, default.methods[0].smoothing) == (
        cart["tangent_weight"],
        CART_SMOOTHING,
    )
    for name in ("old_seed0", "new_seed0"):
        assert seen[name].deterministic_fraction == mb.BenchConfig().deterministic_fraction
        assert (seen[name].methods[0].tangent_weight, seen[name].methods[0].smoothing) == (0.0, 0.0)


def test_the_cost_table_marks_eval_and_train_against_the_stage_target(qcnet_cost):
    def row(stages, eval_x, train_x):
        return dict(
            map="m", threads=2, config="new", stages=stages, eval_ms=1.0, train_diff_ms=1.0,
            eval_x=eval_x, train_x=train_x, train_diff_x=1.0, diff_adds_x=1.0,
            eval_min_x=eval_x, train_min_x=train_x, diff_adds_min_x=1.0,
        )  # fmt: skip

    target = qcnet_cost.TARGETS["cart"]
    lines = qcnet_cost.cost_table([row("cart", target - 0.01, target + 0.01), row("all", 1.2, 1.2)])
    cart, whole = (line.split(" | ") for line in lines.splitlines()[2:])
    assert "✗" not in cart[4] and "✗" in cart[5]  # eval ×, train ×
    assert "✗" not in cart[10] and "✗" in cart[11]  # their fastest
    assert "✗" not in " ".join(whole)  # under the all-stage target


def test_the_predict_table_puts_every_run_side_by_side(qcnet_cost):
    def row(stage, value, mp="online+diffusion", subset="all"):
        return {"stage": stage, "subset": subset, "map": mp, "minADE": value, "minFDE": 2 * value, "MR": 0.1}

    results = {
        "old": {"rows": [row("-", 1.0, mp="online"), row("pl2pl", 3.0), row("pl2pl", 5.0)]},
        "new": {"rows": [row("pl2pl", 2.0), row("all", 4.0)]},
        "new, pl2pl full attention": {"rows": [row("pl2pl", 6.0)]},
    }
    lines = qcnet_cost.predict_quality_table(results).splitlines()
    header = [c.strip() for c in lines[1].strip("|").split("|")]
    assert header[3:6] == ["old minADE", "new minADE", "new, pl2pl full attention minADE"]
    cells = {tuple(c.strip() for c in line.strip("|").split("|")[:3]): line for line in lines[3:]}
    pl2pl = [c.strip() for c in cells["all", "online+diffusion", "pl2pl"].strip("|").split("|")]
    assert pl2pl[3:6] == ["4.000 ± 1.000", "2.000 ± 0.000", "6.000 ± 0.000"]
    everything = [c.strip() for c in cells["all", "online+diffusion", "all"].strip("|").split("|")]
    assert everything[3:6] == ["", "4.000 ± 0.000", ""]  # a stage a run did not train stays empty
    online = [c.strip() for c in cells["all", "online", "-"].strip("|").split("|")]
    assert online[3:6] == ["1.000 ± 0.000", "", ""]  # the baselines sit in old's column
    assert ("all", "online+diffusion", "cart") not in cells  # no run trained it


def test_an_inducing_run_builds_its_pl2pl_refiner_so_and_restores_the_default(qcnet_cost):
    from mapdiffusion.adapters.qcnet import default_diffusion
    from mapdiffusion.adapters.qcnet_stages import DEFAULT_DENOISERS

    before = dict(DEFAULT_DENOISERS["pl2pl"])
    with qcnet_cost._pl2pl_inducing(0):
        assert default_diffusion("pl2pl", 2).config.denoiser.set_inducing == 0
    with pytest.raises(RuntimeError), qcnet_cost._pl2pl_inducing(4):
        assert default_diffusion("pl2pl", 2).config.denoiser.set_inducing == 4
        raise RuntimeError("a failed run")
    assert DEFAULT_DENOISERS["pl2pl"] == before
    assert qcnet_cost.inducing_name(0) == "new, pl2pl full attention"
