"""The sparse training step against dense references."""

import pytest
import torch

from eventsae.sae.sparse import StepBuffers, batch_topk_select, dense_reference_loss, sparse_step


def _params(m: int, d: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    W_dec = torch.nn.functional.normalize(torch.randn(m, d, generator=g), dim=1)
    return {"W_enc": torch.randn(m, d, generator=g), "b_enc": 0.1 * torch.randn(m, generator=g), "W_dec": W_dec,
            "b_dec": 0.1 * torch.randn(d, generator=g)}


def test_batch_topk_select_is_the_flat_topk_in_row_major_order():
    g = torch.Generator().manual_seed(1)
    for B, m, k in [(64, 48, 4), (300, 1000, 7), (16, 2048, 64)]:
        pre = torch.randn(B, m, generator=g)
        rows, cols, vals = batch_topk_select(pre, k * B)
        ref = pre.relu().flatten().topk(k * B)
        assert len(vals) == k * B
        flat = rows * m + cols
        assert torch.equal(flat, torch.sort(ref.indices).values)
        assert torch.equal(vals, pre.flatten()[flat])
        assert torch.all(flat[1:] > flat[:-1])


def test_batch_topk_select_keeps_only_positive_entries_and_handles_ties():
    pre = -torch.ones(10, 20)
    pre[0, :3] = 1.0  # 3 positive entries, budget 5
    rows, cols, vals = batch_topk_select(pre, 5)
    assert vals.tolist() == [1.0, 1.0, 1.0] and rows.tolist() == [0, 0, 0]
    tied = torch.ones(4, 8)  # every entry equal: exactly the budget is kept
    rows, cols, vals = batch_topk_select(tied, 10)
    assert len(vals) == 10


def test_sparse_gradients_match_autograd_with_and_without_auxk():
    B, d, m, k = 96, 16, 40, 3
    p = _params(m, d)
    x = torch.randn(B, d, generator=torch.Generator().manual_seed(2))
    dead = torch.zeros(m, dtype=torch.bool)
    dead[::4] = True
    for aux in (0.0, 0.25):
        res = sparse_step(p, x, k, dead=dead, aux_coef=aux, k_aux=4)
        q = {n: t.clone().requires_grad_(True) for n, t in p.items()}
        loss = dense_reference_loss(q, x, k, dead=dead, aux_coef=aux, k_aux=4)
        loss.backward()
        assert abs(res.sse / B + res.aux_loss - loss.item()) < 1e-4 * loss.item()
        for n in p:
            torch.testing.assert_close(res.grads[n], q[n].grad, rtol=1e-4, atol=1e-4)
        assert res.nnz == k * B
        assert (res.aux_loss > 0) == (aux > 0)


def test_a_step_into_reused_buffers_gives_the_same_bits_as_into_new_tensors():
    B, d, m, k = 128, 24, 256, 4
    p = _params(m, d, seed=3)
    x = torch.randn(B, d, generator=torch.Generator().manual_seed(4))
    dead = torch.zeros(m, dtype=torch.bool)
    dead[::3] = True
    bufs = StepBuffers()
    for name, shape in (("pre", (B, m)), ("W_enc", (m, d)), ("W_dec", (m, d))):
        bufs.get(name, shape, p["W_enc"]).fill_(float("nan"))  # whatever the buffers held before is ignored
    for aux in (0.0, 0.25):
        new = sparse_step(p, x, k, dead=dead, aux_coef=aux, k_aux=4)
        into = sparse_step(p, x, k, dead=dead, aux_coef=aux, k_aux=4, buffers=bufs)
        for n in p:
            assert torch.equal(into.grads[n], new.grads[n]), n
        assert into.grads["W_enc"].data_ptr() == bufs.get("W_enc", (m, d), p["W_enc"]).data_ptr()
        assert (into.sse, into.aux_loss, into.min_kept) == (new.sse, new.aux_loss, new.min_kept)
        assert (into.aux_loss > 0) == (aux > 0)


@pytest.mark.parametrize("fused", [True, False])
def test_adam_matches_torch_optim_adam(fused):
    from eventsae.sae.training import Adam

    g = torch.Generator().manual_seed(3)
    ours = {"a": torch.randn(5, 4, generator=g), "b": torch.randn(7, generator=g)}
    ref = [torch.nn.Parameter(t.clone()) for t in ours.values()]
    opt = torch.optim.Adam(ref, lr=1e-2, betas=(0.9, 0.99))
    adam = Adam(ours, (0.9, 0.99), fused=fused)
    for step in range(5):
        grads = {"a": torch.randn(5, 4, generator=g), "b": torch.randn(7, generator=g)}
        lr, scale = 1e-2 * (step + 1) / 5, [1.0, 0.3][step % 2]  # scale: a gradient-clipping factor
        for p, gr in zip(ref, grads.values()):
            p.grad = gr.clone() * scale
        for group in opt.param_groups:
            group["lr"] = lr
        opt.step()
        adam.step(ours, grads, lr, grad_scale=scale)
    for p, t in zip(ref, ours.values()):
        torch.testing.assert_close(t, p.detach(), rtol=1e-6, atol=1e-7)
