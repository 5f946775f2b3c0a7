"""Rule cost: a configuration-space map of the host's semantic raster, M_rule_k = G_sigma * D_k(mask_k) and
M_hat_rule = logit(clip(M_rule, 0.01, 0.99)) (CONTRACT.md, "Rule cost").

An anchor's cost samples the map at each pose's centre point, so the map must already hold the ego's extent: a
cell of D_k(mask_k) is 1 where the ego box centred there would overlap the class (its configuration-space
obstacle). The box is taken at heading 0: the anchors head roughly along +x (the world's roads curve by at most
0.012 1/m, a few degrees over the grid), so the C-space of the box is the mask dilated by a rectangle, the ego's half
length along the rows (x) and its half width plus a lateral margin along the columns (y). The margin is a
clearance kept beside the ego, so it widens only the lateral reach. The dilation runs on a fine working grid (cells
of about `rule_cell_m`), then each cost-grid cell takes the mean over the fine cells it covers (the share of the
cell in C-space), so a margin of a quarter metre is not lost to the cost grid's metre-wide columns. Moving agents
get their own margin; it does not grow with ego speed because the rule graph has no ego input (its inputs are the
raster, the anchors, the scores and lambda). Offroad is dilated the same way, which erodes the road by the box:
a cell counts as road only if the whole box fits on road there. Drivability is the route lane's corridor, the
thin centreline stripe widened laterally by the lane's half width, not the stripe itself.
Everything is a max-pool with stride 1, an average pool, a bilinear resize and a convolution, so it exports to ONNX
(MaxPool, AveragePool, Resize, Conv) with the raster's size dynamic."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from model.config import PlanSConfig

# wote semantic ids: 0 background, 1 road, 2 walkway, 3 centerline, 4 static object, 5 vehicle, 6 pedestrian, 7 ego
NUM_CLASSES = 8
DYNAMIC_IDS = (5, 6)
STATIC_IDS = (4,)
# CONTRACT.md: offroad = not {1, 3}, so everything but road and the route centreline, objects and the ego included.
# Where an object stands on the road its box is then charged twice (its own channel and offroad), and the ego's own
# box around the origin is an off-road obstacle every anchor starts in; the margins are fitted with that in place
ROAD_IDS = (1, 3)
OFFROAD_IDS = tuple(i for i in range(NUM_CLASSES) if i not in ROAD_IDS)  # (0, 2, 4, 5, 6, 7)
DRIVABLE_IDS = (3,)
RULE_CLIP = 0.01
TOUCH_EPS = 1e-9  # boxes that only touch do not overlap, whatever the rounding of reach / cell


def class_masks(semantic: torch.Tensor) -> torch.Tensor:
    """Semantic ids (B, Hs, Ws) -> channel masks (B, 4, Hs, Ws) in {0, 1}: dynamic, offroad, static, and the route
    centreline (the seed of the drivability corridor)."""
    onehot = (
        semantic.long().unsqueeze(1) == torch.arange(NUM_CLASSES, device=semantic.device).view(1, -1, 1, 1)
    ).float()

    def any_of(ids: tuple[int, ...]) -> torch.Tensor:
        return onehot[:, list(ids)].sum(dim=1)  # (B, Hs, Ws)

    return torch.stack([any_of(DYNAMIC_IDS), any_of(OFFROAD_IDS), any_of(STATIC_IDS), any_of(DRIVABLE_IDS)], dim=1)


def reach_cells(reach_m: float, cell_m: float) -> int:
    """How many cells either side a segment of half length reach_m centred on a cell centre enters: the largest
    k >= 0 with k * cell_m < reach_m + cell_m / 2 (the segment overlaps that cell's square, touching is not)."""
    return max(0, math.ceil(reach_m / cell_m + 0.5 - TOUCH_EPS) - 1)


def dilate(mask: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """Max over the (2 rows + 1) x (2 cols + 1) window centred on each cell of (B, K, H, W), as two separable
    max-pools; cells beyond the grid are unknown and add nothing (max-pool pads with -inf)."""
    mask = F.max_pool2d(mask, (2 * rows + 1, 1), stride=1, padding=(rows, 0))  # along x
    return F.max_pool2d(mask, (1, 2 * cols + 1), stride=1, padding=(0, cols))  # along y


def configuration_space(masks: torch.Tensor, cfg: PlanSConfig) -> torch.Tensor:
    """D_k of every channel of masks (B, 4, Hf, Wf) on the rule's fine grid: dynamic, offroad and static dilated by
    the ego box plus their lateral margins, the centreline widened laterally into the lane corridor."""
    cx, cy = cfg.rule_cell
    rows = reach_cells(cfg.rule_half_length, cx)
    lateral = (cfg.rule_margin_dynamic, cfg.rule_margin_offroad, cfg.rule_margin_static)
    out = [dilate(masks[:, k : k + 1], rows, reach_cells(cfg.rule_half_width + m, cy)) for k, m in enumerate(lateral)]
    out.append(dilate(masks[:, 3:4], 0, reach_cells(cfg.rule_lane_half_width, cy)))
    return torch.cat(out, dim=1)  # (B, 4, Hf, Wf)


def gaussian_kernel(sigma: float) -> torch.Tensor:
    """Normalised 1-D Gaussian of radius ceil(3 sigma) cells."""
    radius = max(1, math.ceil(3.0 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def gaussian_blur(masks: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian smoothing of (B, K, H, W), edges replicated so borders keep their value; sigma 0 is none."""
    if sigma <= 0.0:
        return masks
    k = gaussian_kernel(sigma).to(masks)
    r, ch = k.numel() // 2, masks.shape[1]
    x = F.pad(masks, (r, r, r, r), mode="replicate")
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(ch, 1, 1, -1), groups=ch)  # along W
    return F.conv2d(x, k.view(1, 1, -1, 1).expand(ch, 1, -1, 1), groups=ch)  # along H


def rule_cost_map(semantic: torch.Tensor, cfg: PlanSConfig) -> torch.Tensor:
    """M_rule = G_sigma * D_k(mask_k) on the cost grid: (B, Hs, Ws) ids of any resolution over the grid's extent ->
    (B, 4, H, W) in [0, 1]."""
    fh, fw = cfg.rule_factor
    masks = F.interpolate(
        class_masks(semantic), size=(cfg.grid_h * fh, cfg.grid_w * fw), mode="bilinear", align_corners=False
    )  # (B, 4, Hf, Wf): the raster on the rule's fine grid (an identity at that resolution)
    shares = F.avg_pool2d(configuration_space(masks, cfg), (fh, fw))  # (B, 4, H, W): share of each cell in C-space
    return gaussian_blur(shares, cfg.rule_sigma)


def rule_cost_logits(semantic: torch.Tensor, cfg: PlanSConfig) -> torch.Tensor:
    """M_hat_rule = logit(clip(M_rule, 0.01, 0.99)): (B, Hs, Ws) ids -> (B, 4, H, W)."""
    return torch.logit(torch.clamp(rule_cost_map(semantic, cfg), RULE_CLIP, 1.0 - RULE_CLIP))
