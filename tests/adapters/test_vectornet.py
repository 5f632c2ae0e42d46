"""The VectorNet adapter: identity when fresh, gradients to the denoiser, carried channels, edge cases."""

from __future__ import annotations

import pytest
import torch
from torch_geometric.data import Data

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, cartesian
from mapdiffusion.adapters.vectornet import (
    PREDICTOR,
    VectorNetRefiner,
    VectorSchema,
    diffusion_config,
    vector_diffusion_loss,
)
from mapdiffusion.models.vectornet import VectorNet
from mapdiffusion.models.vectornet_layout import vector_layout
from mapdiffusion.models.vectornet_predictor import (
    VectorNetPredictor,
    VectorNetPredictorConfig,
    trajectory_loss,
)

A = 2  # attributes
D = 4 + A + 1  # + polyline id


def _diffusion(randomise=False, kind="transformer"):
    torch.manual_seed(0)
    model = MapDiffusion(diffusion_config(A, denoiser=DenoiserConfig(kind=kind, hidden_dim=16, depth=1)))
    if randomise:
        with torch.no_grad():
            for p in model.denoiser.parameters():
                if p.abs().max() == 0:
                    p.normal_(0, 0.05)
    return model


def _map(counts, seed=0):
    """Flat map rows for scenes with ``counts[b]`` polylines of 1..5 vectors; rows and ids as VectorNet."""
    g = torch.Generator().manual_seed(seed)
    rows, index, batch, pl = [], [], [], 0
    for b, n in enumerate(counts):
        for local in range(n):
            k = int(torch.randint(1, 6, (1,), generator=g))
            pts = torch.randn(k + 1, 2, generator=g).cumsum(0) * 3
            attr = torch.rand(1, A, generator=g).expand(k, A)
            rows.append(torch.cat([pts[:-1], pts[1:], attr, torch.full((k, 1), float(local))], -1))
            index += [pl] * k
            batch.append(b)
            pl += 1
    if not rows:
        return torch.zeros(0, D), torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    return torch.cat(rows), torch.tensor(index), torch.tensor(batch)


def _vectornet():
    torch.manual_seed(1)
    return VectorNet(D, hidden_dim=16).eval()


@pytest.mark.parametrize(
    "counts", [[3, 5, 1], [1], [0, 2], [4, 0, 0, 2]], ids=["mixed", "one", "first-empty", "gaps"]
)
@pytest.mark.parametrize("kind", ["transformer", "unet1d"])
def test_fresh_refiner_gives_the_host_output_bit_for_bit(counts, kind):
    host = _vectornet()
    rows, index, batch = _map(counts)
    num_scenes = len(counts)
    direct = host(rows, index, batch, num_scenes=num_scenes)
    wrapped = VectorNetRefiner(host, _diffusion(kind=kind))(rows, index, batch, num_scenes=num_scenes)
    assert torch.equal(wrapped, direct)
    # keyword call, and the host's own arguments after the map pass through
    origin = torch.randn(num_scenes, 2)
    again = VectorNetRefiner(host, _diffusion())(
        polyline_batch=batch, vectors=rows, polyline_index=index, origin=origin
    )
    assert torch.equal(again, host(rows, index, batch, origin=origin))


def test_empty_map_is_passed_through():
    host = _vectornet()
    rows, index, batch = _map([])
    out = VectorNetRefiner(host, _diffusion(randomise=True))(rows, index, batch)
    assert out.shape == (0, 16)


def test_fresh_refiner_around_the_predictor_is_bit_identical_and_trains_the_denoiser():
    torch.manual_seed(2)
    predictor = VectorNetPredictor(
        VectorNetPredictorConfig(map_vector_dim=D, agent_vector_dim=6, future_steps=3, hidden_dim=16)
    )
    rows, index, batch = _map([2, 3])
    agents = torch.randn(6, 6)
    call = (
        rows,
        index,
        batch,
        agents,
        torch.tensor([0, 0, 1, 1, 2, 2]),
        torch.tensor([0, 1, 1]),
        torch.tensor([0, 1]),
    )
    diffusion = _diffusion()
    model = VectorNetRefiner(predictor, diffusion, schema=PREDICTOR)
    out = model(*call)
    ref = predictor(*call)
    assert torch.equal(out.trajectories, ref.trajectories) and torch.equal(out.logits, ref.logits)
    trajectory_loss(out, torch.randn(2, 3, 2)).total.backward()
    grads = [p.grad for p in diffusion.denoiser.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0


def test_host_loss_gradients_reach_the_denoiser():
    host = _vectornet()
    diffusion = _diffusion()
    rows, index, batch = _map([3, 2])
    VectorNetRefiner(host, diffusion)(rows, index, batch).square().sum().backward()
    grads = {n: p.grad for n, p in diffusion.denoiser.named_parameters() if p.grad is not None}
    assert grads and any(float(g.abs().sum()) > 0 for g in grads.values())


def test_trained_refiner_moves_only_coordinates_and_keeps_row_order():
    diffusion = _diffusion(randomise=True)
    host = _vectornet()
    model = VectorNetRefiner(host, diffusion)
    rows, index, batch = _map([3, 4, 1], seed=3)
    perm = torch.randperm(rows.shape[0], generator=torch.Generator().manual_seed(0))
    rows, index = rows[perm], index[perm]  # rows need not be grouped
    refined = model.refine_vectors(rows, index, batch)
    assert refined.shape == rows.shape
    assert not torch.equal(refined[:, :4], rows[:, :4])
    assert torch.equal(refined[:, 4:], rows[:, 4:])  # attributes and polyline ids carried
    # the same as refining the padded map directly, row for row
    layout = vector_layout(index, batch, min_points=diffusion.config.min_points)
    dense = diffusion.refine(layout.to_dense(rows), layout.element_mask, layout.point_mask).refined
    assert torch.equal(refined, layout.to_rows(dense))


def test_single_vector_polylines_are_padded_to_min_points():
    diffusion = _diffusion(randomise=True)
    rows = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.1, 0.2, 0.0], [3.0, 1.0, 3.0, 4.0, 0.1, 0.2, 1.0]])
    model = VectorNetRefiner(_vectornet(), diffusion)
    assert model.layout(torch.tensor([0, 1]), torch.tensor([0, 0])).shape == (1, 2, 2)
    out = model.refine_vectors(rows, torch.tensor([0, 1]), torch.tensor([0, 0]))
    assert out.shape == rows.shape and torch.isfinite(out).all()


def test_diffusion_loss_uses_the_ground_truth_vectors():
    diffusion = _diffusion(randomise=True)
    model = VectorNetRefiner(_vectornet(), diffusion)
    rows, index, batch = _map([3, 2], seed=4)
    gt = rows.clone()
    gt[:, :4] += 0.5
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    loss = model.diffusion_loss(rows, index, batch, target_vectors=gt, generator=g())
    same = model.diffusion_loss(rows, index, batch, target_vectors=rows, generator=g())
    direct = vector_diffusion_loss(diffusion, rows, gt, index, batch, generator=g())
    assert torch.equal(loss, direct) and float(loss.detach()) > float(same.detach())
    loss.backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in diffusion.parameters())
    with pytest.raises(ValueError, match="target_vectors must have the shape"):
        model.diffusion_loss(rows, index, batch, target_vectors=rows[:-1])


class _DataHost(torch.nn.Module):
    """A host that takes one torch_geometric ``Data`` (as upstream VectorNets do)."""

    def __init__(self):
        super().__init__()
        self.net = _vectornet()

    def forward(self, data):
        return self.net(data.x, data.cluster, data.polyline_batch)


def test_container_schema_with_torch_geometric_data_and_dicts():
    rows, index, batch = _map([2, 3], seed=5)
    data = Data(x=rows, cluster=index, polyline_batch=batch)
    host = _DataHost()
    schema = VectorSchema(
        vectors="x", polyline_index="cluster", polyline_batch="polyline_batch", container="data"
    )
    diffusion = _diffusion()
    assert torch.equal(VectorNetRefiner(host, diffusion, schema=schema)(data), host(data))
    trained = VectorNetRefiner(host, _diffusion(randomise=True), schema=schema)
    out = trained(data)
    assert data.x is rows  # the caller's object is not modified
    assert not torch.equal(out, host(data))

    class DictHost(torch.nn.Module):
        def forward(self, batch):
            return batch["x"].sum() + batch["cluster"].sum()

    dict_schema = VectorSchema(vectors="x", polyline_index="cluster", polyline_batch="pb", container="batch")
    inputs = {"x": rows, "cluster": index, "pb": batch}
    assert torch.equal(
        VectorNetRefiner(DictHost(), diffusion, schema=dict_schema)(inputs), DictHost()(inputs)
    )


def test_bad_setups_are_refused_with_clear_messages():
    host = _vectornet()
    with pytest.raises(ValueError, match="vectornet codec"):
        VectorNetRefiner(host, MapDiffusion(MapDiffusionConfig(codec=cartesian())))
    with pytest.raises(ValueError, match="does not take"):
        VectorNetRefiner(host, _diffusion(), schema=PREDICTOR)
    with pytest.raises(TypeError, match="MapDiffusion"):
        VectorNetRefiner(host, host)
    model = VectorNetRefiner(host, _diffusion())
    rows, index, batch = _map([2])
    with pytest.raises(ValueError, match=r"map vectors must have shape \(V, D=7\)"):
        model(rows[:, :5], index, batch)
    with pytest.raises(TypeError, match="do not fit VectorNet.forward"):
        model(rows, index, batch, bogus=1)
    data_host = _DataHost()
    missing = VectorNetRefiner(data_host, _diffusion(), schema=VectorSchema(container="data"))
    with pytest.raises(ValueError, match="no field of 'data' 'vectors'"):
        missing(Data(x=rows))


def test_batched_refinement_equals_per_scene_refinement():
    """Scenes with different polyline counts do not leak into each other through the padding."""
    model = VectorNetRefiner(_vectornet(), _diffusion(randomise=True).eval())
    counts = [3, 1, 5]
    rows, index, batch = _map(counts, seed=6)
    batched = model.refine_vectors(rows, index, batch)
    for b in range(len(counts)):
        own = batch[index] == b
        polylines = (batch == b).nonzero()[:, 0]
        local = torch.searchsorted(polylines, index[own])
        alone = model.refine_vectors(rows[own], local, torch.zeros(len(polylines), dtype=torch.long))
        torch.testing.assert_close(batched[own], alone, rtol=1e-5, atol=1e-5)
