"""Attention-level coupling: the cost gate, the deformable attention and the cost prior
against plain float64 loop re-implementations."""

import numpy as np
import torch

from model.config import ResWorldConfig
from model.coupling import CostGate, CostGatedDeformableAttention, CostPrior, NoGate
from tests.model.reference import bilinear_np

CFG = ResWorldConfig(
    grid_h=20,
    grid_w=20,
    bev_channels=8,
    query_dim=16,
    prior_grid=5,
    prior_heads=2,
    deform_heads=8,
    deform_points=3,
    deform_offset_m=2.0,
    horizon=4,
)
EXTENT = (CFG.x_min, CFG.x_max, CFG.y_min, CFG.y_max)


def _randomise(module: torch.nn.Module, seed: int = 0) -> None:
    torch.manual_seed(seed)
    for p in module.parameters():
        torch.nn.init.normal_(p, std=0.3)


def _inputs(b: int = 2, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, CFG.horizon, CFG.query_dim, generator=g)
    ref = torch.stack(
        [
            torch.empty(b, CFG.horizon).uniform_(-20, 20, generator=g),
            torch.empty(b, CFG.horizon).uniform_(-10, 10, generator=g),
        ],
        -1,
    )
    bev = torch.randn(b, CFG.bev_channels, CFG.grid_h, CFG.grid_w, generator=g)
    logits = torch.randn(b, 4, CFG.grid_h, CFG.grid_w, generator=g) * 3
    return q, ref, bev, logits


def deform_attn_np(m: CostGatedDeformableAttention, q, ref, bev, logits, gated: bool) -> np.ndarray:
    """Loop over batch, query, head and point: sample, project with the head's slice, weight, gate, sum."""
    cfg = m.cfg
    h_a, p_n, d = cfg.deform_heads, cfg.deform_points, cfg.query_dim
    dh = d // h_a
    W = {k: v.detach().double().numpy() for k, v in m.state_dict().items()}
    q, ref, bev, logits = (x.double().numpy() for x in (q, ref, bev, logits))
    out = np.zeros((q.shape[0], q.shape[1], d))
    for b in range(q.shape[0]):
        for t in range(q.shape[1]):
            off = np.tanh(W["offsets.weight"] @ q[b, t] + W["offsets.bias"]).reshape(h_a, p_n, 2) * cfg.deform_offset_m
            att = (W["weights.weight"] @ q[b, t] + W["weights.bias"]).reshape(h_a, p_n)
            att = np.exp(att - att.max(1, keepdims=True))
            att /= att.sum(1, keepdims=True)
            heads = np.zeros(d)
            for h in range(h_a):
                g = 1 / (1 + np.exp(-W["gate.gate_logit"][h])) if gated else 1.0
                for p in range(p_n):
                    x, y = ref[b, t] + off[h, p]
                    feat = bilinear_np(bev[b], x, y, EXTENT)  # (C,)
                    v = W["value.weight"][h * dh : (h + 1) * dh] @ feat + W["value.bias"][h * dh : (h + 1) * dh]
                    scale = g / (1 + np.exp(-bilinear_np(logits[b], x, y, EXTENT)[h % 4])) if gated else 1.0
                    heads[h * dh : (h + 1) * dh] += att[h, p] * scale * v
            out[b, t] = W["out.weight"] @ heads + W["out.bias"]
    return out


def test_gated_deformable_attention_matches_loop_reference():
    m = CostGatedDeformableAttention(CFG, CostGate(CFG))
    _randomise(m)
    q, ref, bev, logits = _inputs()
    np.testing.assert_allclose(
        m(q, ref, bev, logits).detach().numpy(), deform_attn_np(m, q, ref, bev, logits, True), rtol=1e-4, atol=1e-5
    )


def test_ungated_deformable_attention_matches_loop_reference():
    m = CostGatedDeformableAttention(CFG, NoGate())
    _randomise(m)
    q, ref, bev, logits = _inputs()
    np.testing.assert_allclose(
        m(q, ref, bev, logits).detach().numpy(), deform_attn_np(m, q, ref, bev, logits, False), rtol=1e-4, atol=1e-5
    )


def test_closed_gate_head_contributes_nothing():
    m = CostGatedDeformableAttention(CFG, CostGate(CFG))
    _randomise(m)
    q, ref, bev, logits = _inputs()
    h, dh = 3, CFG.query_dim // CFG.deform_heads
    with torch.no_grad():
        m.gate.gate_logit[h] = -float("inf")  # g_h = 0
        before = m(q, ref, bev, logits)
        m.value.weight[h * dh : (h + 1) * dh] += 5.0  # change what head h would contribute
        m.value.bias[h * dh : (h + 1) * dh] -= 3.0
        assert torch.equal(m(q, ref, bev, logits), before)
        m.gate.gate_logit.fill_(-float("inf"))  # every gate closed: only the output bias is left
        assert torch.allclose(m(q, ref, bev, logits), m.out.bias.expand_as(before))


def test_open_gate_on_saturated_map_equals_ungated_attention():
    """g_h = 1 and sigmoid(M_hat) = 1 at every sampled point: the gate scales by exactly 1."""
    gated = CostGatedDeformableAttention(CFG, CostGate(CFG))
    _randomise(gated)
    ungated = CostGatedDeformableAttention(CFG, NoGate())
    ungated.load_state_dict({k: v for k, v in gated.state_dict().items() if not k.startswith("gate.")})
    with torch.no_grad():
        gated.gate.gate_logit.fill_(float("inf"))
    q, ref, bev, _ = _inputs()
    ref = ref.clamp(-8, 8) * torch.tensor([1.0, 0.5])  # reference points and offsets well inside the grid
    saturated = torch.full((2, 4, CFG.grid_h, CFG.grid_w), 60.0)
    assert torch.allclose(gated(q, ref, bev, saturated), ungated(q, ref, bev, saturated), atol=1e-6)


def test_primary_channel_is_head_mod_four():
    gate = CostGate(CFG)
    assert torch.equal(gate.select.argmax(dim=1), torch.arange(CFG.deform_heads) % 4)


def test_cost_prior_matches_manual_attention():
    prior = CostPrior(CFG)
    _randomise(prior)
    q, _, _, logits = _inputs()
    cost = torch.sigmoid(logits)
    got = prior(q, cost).detach().double()
    # reference: average-pool 4x4 blocks, flatten row-major, project, add PE, multi-head attention by hand
    k = CFG.grid_h // CFG.prior_grid
    pooled = cost.double().view(2, 4, CFG.prior_grid, k, CFG.prior_grid, k).mean(dim=(3, 5)).flatten(2).transpose(1, 2)
    sd = {n: v.detach().double() for n, v in prior.state_dict().items()}
    kv = pooled @ sd["phi_m.weight"].T + sd["phi_m.bias"] + prior.pe.double()
    d, nh = CFG.query_dim, CFG.prior_heads
    wq, wk, wv = sd["attn.in_proj_weight"].split(d)
    bq, bk, bv = sd["attn.in_proj_bias"].split(d)
    Q, K, V = (
        x.view(2, -1, nh, d // nh).transpose(1, 2) for x in (q.double() @ wq.T + bq, kv @ wk.T + bk, kv @ wv.T + bv)
    )
    att = torch.softmax(Q @ K.transpose(-1, -2) / (d // nh) ** 0.5, dim=-1) @ V
    ref = q.double() + att.transpose(1, 2).reshape(2, -1, d) @ sd["attn.out_proj.weight"].T + sd["attn.out_proj.bias"]
    np.testing.assert_allclose(got.numpy(), ref.numpy(), rtol=1e-4, atol=1e-5)


def test_position_encoding_separates_axes():
    pe = CostPrior(CFG).pe.view(CFG.prior_grid, CFG.prior_grid, CFG.query_dim)
    half = CFG.query_dim // 2
    assert torch.allclose(pe[:, 0, :half], pe[:, 3, :half])  # x half depends on the row only
    assert torch.allclose(pe[0, :, half:], pe[4, :, half:])  # y half on the column only
    assert not torch.allclose(pe[0, 0], pe[1, 0]) and not torch.allclose(pe[0, 0], pe[0, 1])
