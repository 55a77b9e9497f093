"""The paper's losses: random picks, MultiGrasp coordinate masking (a gradient test), classification."""

from __future__ import annotations

import numpy as np
import torch

from training.losses import direct_loss, encode_targets, grasp_loss, multigrasp_loss, multigrasp_targets


def test_multigrasp_coordinates_masked_outside_ground_truth_cells() -> None:
    g, s = 7, 224
    # Two images: 2 grasps in image 0 (cells (1, 2) and (5, 6)), 1 grasp in image 1 (cell (3, 3)).
    gt = torch.tensor(
        [
            [[80.0, 40.0, 0.3, 20.0, 40.0], [200.0, 170.0, -0.2, 20.0, 30.0]],
            [[112.0, 112.0, 1.0, 10.0, 50.0], [0.0, 0.0, 0.0, 0.0, 0.0]],
        ]
    )
    count = torch.tensor([2, 1])
    pred = torch.randn(2, 7, g, g, requires_grad=True)
    loss, parts = multigrasp_loss(pred, gt, count, s)
    loss.backward()
    grad = pred.grad
    assert grad is not None
    cells = torch.zeros(2, g, g, dtype=torch.bool)
    cells[0, 1, 2] = cells[0, 5, 6] = cells[1, 3, 3] = True
    coord_grad = grad[:, 1:].abs().sum(dim=1)
    assert torch.all(coord_grad[~cells] == 0)
    assert torch.all(coord_grad[cells] > 0)
    # The whole heatmap is trained.
    assert torch.all(grad[:, 0] != 0)
    assert parts["coords"] > 0 and parts["heatmap"] > 0


def test_multigrasp_targets_place_grasp_in_its_cell() -> None:
    gt = torch.tensor([[[100.0, 50.0, 0.5, 14.0, 28.0]]])
    heat, values = multigrasp_targets(gt, torch.tensor([1]), 7, 140)
    assert heat.sum() == 1 and heat[0, 2, 5] == 1  # x=100 -> 5.0 cells, y=50 -> 2.5 cells
    np.testing.assert_allclose(
        values[0, :, 2, 5].numpy(), [0.0, 0.5, 0.1, 0.2, np.sin(1.0), np.cos(1.0)], rtol=1e-5, atol=1e-6
    )


def test_multigrasp_picks_at_most_five() -> None:
    # Ten grasps in ten distinct cells: each call marks exactly five, not always the same five.
    xs = torch.arange(10, dtype=torch.float32) * 20 + 10
    gt = torch.stack(
        [xs, torch.full_like(xs, 10.0), torch.zeros(10), torch.full((10,), 5.0), torch.full((10,), 5.0)], 1
    )
    gen = torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(10):
        heat, _ = multigrasp_targets(gt[None], torch.tensor([10]), 10, 200, generator=gen)
        assert heat.sum() == 5
        seen.add(tuple(heat[0, 0].nonzero().flatten().tolist()))
    assert len(seen) > 1


def test_direct_loss_picks_one_random_grasp() -> None:
    gt = torch.tensor([[[50.0, 50.0, 0.0, 10.0, 20.0], [150.0, 150.0, 1.0, 10.0, 20.0]]])
    t = encode_targets(gt[0], 200)
    gen = torch.Generator().manual_seed(1)
    losses = {round(float(direct_loss(t[:1], gt, torch.tensor([2]), 200, gen)), 6) for _ in range(20)}
    # Predicting the first grasp exactly: the loss is 0 when it is picked, positive when the other is.
    assert 0.0 in losses and len(losses) == 2


def test_classification_term_and_unknown_labels() -> None:
    out = {"grasp": torch.zeros(2, 6, requires_grad=True), "class_logits": torch.zeros(2, 3, requires_grad=True)}
    gt = torch.zeros(2, 1, 5)
    _, parts = grasp_loss("direct", out, gt, torch.tensor([1, 1]), torch.tensor([0, -1]), 100)
    np.testing.assert_allclose(parts["class"], np.log(3), rtol=1e-6)
    _, parts = grasp_loss("direct", out, gt, torch.tensor([1, 1]), torch.tensor([-1, -1]), 100)
    assert parts["class"] == 0.0


def test_two_grasps_in_one_cell_give_a_stable_target() -> None:
    # Both grasps lie in cell (0, 0); whichever order they are drawn in, the first listed one is the target.
    gt = torch.tensor([[[5.0, 5.0, 0.0, 4.0, 8.0], [15.0, 15.0, 1.0, 4.0, 8.0]]])
    gen = torch.Generator().manual_seed(0)
    for _ in range(10):
        heat, values = multigrasp_targets(gt, torch.tensor([2]), 7, 140, generator=gen)
        assert heat.sum() == 1
        np.testing.assert_allclose(values[0, :2, 0, 0].numpy(), [0.25, 0.25], atol=1e-6)
