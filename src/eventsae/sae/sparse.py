"""Batch top-k selection and the sparse forward/backward pass of BatchTopK training.

Cost per step (B rows, d inputs, m features, kB kept pairs): one dense encoder
matmul (B*d*m), a selection pass over the B*m pre-activations, and sparse
products of cost kB*d for the decoder, its gradient, the gradient of the kept
pre-activations (a sampled dense-dense product) and the encoder gradient. A dense
implementation runs five B*d*m matmuls (encoder, decoder, and three in the
backward pass); this one runs one.

Gradients are written out by hand (checked against autograd in the tests): the
selection is piecewise constant, so gradients flow only through the kept values.

The sparse products write straight into their outputs (``addmm`` with ``beta=0``
and ``out=``, which skips the zero fill and the copy of ``torch.sparse.mm``), and a
trainer can pass the buffers of the dense outputs it needs every step
(:class:`StepBuffers`): a new buffer of tens of MB is mapped fresh from the OS and
page-faulted on every step, which at d = 1024, m = 8192 costs more than the sparse
products themselves. The results are the same bits either way.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from eventsae import devices


def _csr(crow: torch.Tensor, col: torch.Tensor, vals: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    with warnings.catch_warnings():  # torch flags CSR as "beta"; the CPU ops used here are stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, vals, shape, check_invariants=False)

_STRIDES = (61, 59, 53, 47, 43, 41, 37, 31)


def _sample_stride(m: int) -> int:
    """A prime stride that does not divide m, so a strided sample visits every feature."""
    return next(s for s in _STRIDES if m % s)


def batch_topk_select(pre: torch.Tensor, n_keep: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``n_keep`` largest positive entries of ``pre`` [B, m], in row-major order.

    Returns (rows, cols, vals), each [nnz] with nnz = n_keep (fewer when fewer
    entries are positive). Equal to ``pre.relu().flatten().topk(n_keep)`` up to
    ties, but found without sorting: a strided sample gives a lower bound t that
    about 1.2 * n_keep entries exceed, a masked pass collects those candidates in
    order, and a selection among them gives the exact cut.
    """
    B, m = pre.shape
    flat = pre.reshape(-1)
    n = flat.numel()
    if n_keep <= 0:
        e = pre.new_zeros(0, dtype=torch.int64)
        return e, e, pre.new_zeros(0)
    stride = _sample_stride(m)
    sample = flat[::stride]
    ns = sample.numel()
    q = n_keep / n
    r = int(min(ns, math.ceil(q * ns * 1.2 + 6.0 * math.sqrt(q * ns) + 16)))
    t_lo = float(sample.kthvalue(ns - r + 1).values) if r < ns else 0.0
    idx = torch.nonzero(flat > max(t_lo, 0.0)).squeeze(1)
    if idx.numel() < n_keep and t_lo > 0.0:  # the sample bound was too high: take every positive entry
        idx = torch.nonzero(flat > 0.0).squeeze(1)
    vals = flat[idx]
    if vals.numel() > n_keep:
        kth = vals.kthvalue(vals.numel() - n_keep + 1).values
        keep = vals > kth
        need = n_keep - int(keep.sum())
        if need > 0:  # entries equal to the cut value: keep the first ones
            eq = vals == kth
            keep |= eq & (torch.cumsum(eq, 0) <= need)
        idx, vals = idx[keep], vals[keep]
    return idx // m, idx % m, vals


def _arange_like(t: torch.Tensor, n: int) -> torch.Tensor:
    """``torch.arange(n)`` (int64) made from ``t``, so it lives wherever ``t`` does (a GPU batch's device)."""
    return t.new_ones(n, dtype=torch.int64).cumsum(0) - 1


def _mm_into(sparse: torch.Tensor, dense: torch.Tensor, out: torch.Tensor | None) -> torch.Tensor:
    """sparse @ dense written into ``out`` (a new tensor when None); ``out``'s old values are ignored."""
    if out is None:
        out = dense.new_empty(sparse.shape[0], dense.shape[1])  # on dense's device
    return torch.addmm(out, sparse, dense, beta=0.0, out=out)


def _index_dtype(nnz: int) -> torch.dtype:
    return torch.int32 if nnz < 2**31 - 1 else torch.int64


@dataclass
class SparseCode:
    """A sparse code Z [B, m] with its CSR layout and the CSR layout of Z^T [m, B].

    ``vals`` are the code values in row-major order; ``to_t`` permutes row-major
    entries into feature-major order, so ``transposed(v)`` is a [m, B] CSR tensor
    with values ``v`` (given in row-major order)."""

    rows: torch.Tensor
    cols: torch.Tensor
    vals: torch.Tensor
    shape: tuple[int, int]
    crow: torch.Tensor
    col_idx: torch.Tensor
    t_crow: torch.Tensor
    t_col_idx: torch.Tensor
    to_t: torch.Tensor

    @classmethod
    def build(cls, rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, shape: tuple[int, int], *, row_sorted: bool) -> "SparseCode":
        B, m = shape
        if not row_sorted:
            order = torch.argsort(rows * m + cols)
            rows, cols, vals = rows[order], cols[order], vals[order]
        it = _index_dtype(vals.numel())
        crow = rows.new_zeros(B + 1, dtype=it)  # every index tensor on the code's device
        crow[1:] = torch.cumsum(torch.bincount(rows, minlength=B), 0)
        to_t = torch.sort(cols.to(torch.int32), stable=True).indices
        t_crow = rows.new_zeros(m + 1, dtype=it)
        t_crow[1:] = torch.cumsum(torch.bincount(cols, minlength=m), 0)
        return cls(rows, cols, vals, (B, m), crow, cols.to(it), t_crow, rows[to_t].to(it), to_t)

    @property
    def nnz(self) -> int:
        return int(self.vals.numel())

    def csr(self, vals: torch.Tensor | None = None) -> torch.Tensor:
        v = self.vals if vals is None else vals
        return _csr(self.crow, self.col_idx, v, self.shape)

    def transposed(self, vals: torch.Tensor) -> torch.Tensor:
        return _csr(self.t_crow, self.t_col_idx, vals[self.to_t], (self.shape[1], self.shape[0]))

    def matmul(self, dense: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Z @ dense, [B, m] @ [m, n] -> [B, n] (into ``out`` when given)."""
        return _mm_into(self.csr(), dense, out)

    def t_matmul(self, vals: torch.Tensor, dense: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Z(vals)^T @ dense, [m, B] @ [B, n] -> [m, n] (into ``out`` when given)."""
        return _mm_into(self.transposed(vals), dense, out)

    def sampled_dot(self, left: torch.Tensor, right_t: torch.Tensor) -> torch.Tensor:
        """(left @ right_t.T) at the code's entries: [nnz], left [B, n], right_t [m, n]."""
        out = torch.sparse.sampled_addmm(self.csr(), left, right_t.t(), beta=0.0)
        # the values of a sparse result, named on left's device (where they are; a simulated device needs telling)
        return devices.to_device(out.values(), devices.device_of(left))

    def feature_sum(self, vals: torch.Tensor) -> torch.Tensor:
        """Sum of ``vals`` per feature, [m]."""
        return vals.new_zeros(self.shape[1]).index_add_(0, self.cols, vals)


class StepBuffers:
    """Reusable outputs of :func:`sparse_step`: the pre-activations [B, m] and the weight gradients [m, d].

    The gradients a step returns live in these buffers until the next step with the same buffers overwrites them."""

    def __init__(self) -> None:
        self._bufs: dict[str, torch.Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """The buffer ``name`` of ``shape``, with ``like``'s dtype and device (made anew when either differs)."""
        buf = self._bufs.get(name)
        if buf is None or tuple(buf.shape) != shape or buf.device != like.device or buf.dtype != like.dtype:
            buf = self._bufs[name] = like.new_empty(shape)
        return buf


@dataclass
class StepResult:
    """Gradients and statistics of one training batch (normalised units)."""

    grads: dict[str, torch.Tensor]
    sse: float          # sum over the batch of ||x_n - x_hat_n||^2
    total_ss: float     # sum over the batch of ||x_n - mean_batch(x_n)||^2
    aux_loss: float     # lambda_aux * mean_b ||e - e_hat||^2 (0 when off)
    nnz: int
    min_kept: float     # smallest kept pre-activation (the batch's cut)
    fired: torch.Tensor  # [m] bool, features in the batch's top-k
    n_dead: int


def sparse_step(
    params: dict[str, torch.Tensor],
    x: torch.Tensor,
    k: int,
    *,
    dead: torch.Tensor | None = None,
    aux_coef: float = 0.0,
    k_aux: int = 0,
    buffers: StepBuffers | None = None,
) -> StepResult:
    """Loss gradients of a BatchTopK SAE on a normalised batch ``x`` [B, d].

    params: W_enc [m, d], b_enc [m], W_dec [m, d] (unit rows), b_dec [d].
    Loss = mean_b ||x - x_hat||^2 + aux_coef * mean_b ||e - e_hat||^2, where e is
    the detached residual x - x_hat and e_hat = sum of the top-``k_aux`` dead
    latents' pre-activations times their decoder rows (no b_dec). Both terms are
    squared L2 norms per row in the same normalised units (E||x||^2 = d), so
    aux_coef is a plain ratio; the pre-activations enter AuxK before the ReLU so
    that latents whose pre-activations are all negative still get a gradient.
    ``buffers``: where to write the pre-activations and the weight gradients (see
    :class:`StepBuffers`); None: new tensors.
    """
    W_enc, b_enc, W_dec, b_dec = params["W_enc"], params["b_enc"], params["W_dec"], params["b_dec"]
    B = x.shape[0]
    m, d = W_enc.shape
    xc = x - b_dec
    if buffers is None:
        pre = torch.addmm(b_enc, xc, W_enc.t())  # [B, m]
        gW_dec = gW_enc = None
    else:
        pre = torch.addmm(b_enc, xc, W_enc.t(), out=buffers.get("pre", (B, m), W_enc))
        gW_dec, gW_enc = buffers.get("W_dec", (m, d), W_dec), buffers.get("W_enc", (m, d), W_enc)
    rows, cols, vals = batch_topk_select(pre, k * B)
    code = SparseCode.build(rows, cols, vals, (B, m), row_sorted=True)
    x_hat = code.matmul(W_dec) + b_dec
    err = x_hat - x
    sse = float(err.pow(2).sum())
    G = err * (2.0 / B)  # dL/dx_hat
    g_vals = code.sampled_dot(G, W_dec)  # dL/dz at the kept entries (ReLU slope 1 there)
    gW_dec = code.t_matmul(vals, G, gW_dec)
    gW_enc = code.t_matmul(g_vals, xc, gW_enc)
    gb_enc = code.feature_sum(g_vals)
    fired = cols.new_zeros(m, dtype=torch.bool)  # on the parameters' device, as every tensor below
    fired[cols] = True

    aux_loss = 0.0
    n_dead = 0 if dead is None else int(dead.sum())
    if dead is not None and aux_coef > 0 and n_dead > 0 and k_aux > 0:
        dead_idx = torch.nonzero(dead).squeeze(1)
        ka = min(k_aux, n_dead)
        a_vals, local = pre.index_select(1, dead_idx).topk(ka, dim=1, sorted=False)
        a_feat, order = dead_idx[local].sort(dim=1)
        a_vals = a_vals.gather(1, order)
        a_rows = _arange_like(pre, B).repeat_interleave(ka)
        aux = SparseCode.build(a_rows, a_feat.reshape(-1), a_vals.reshape(-1), (B, m), row_sorted=True)
        e_hat = aux.matmul(W_dec)
        diff = e_hat + err.detach()  # e_hat - e with e = -err
        aux_loss = aux_coef * float(diff.pow(2).sum()) / B
        Ga = diff * (2.0 * aux_coef / B)
        g_a = aux.sampled_dot(Ga, W_dec)
        gW_dec += aux.t_matmul(aux.vals, Ga)
        gW_enc += aux.t_matmul(g_a, xc)
        gb_enc += aux.feature_sum(g_a)

    gb_dec = G.sum(0) - gb_enc @ W_enc  # x_hat's bias plus the encoder's input shift x - b_dec
    total_ss = float((x - x.mean(0)).pow(2).sum())
    return StepResult(
        grads={"W_enc": gW_enc, "b_enc": gb_enc, "W_dec": gW_dec, "b_dec": gb_dec},
        sse=sse,
        total_ss=total_ss,
        aux_loss=aux_loss,
        nnz=code.nnz,
        min_kept=float(vals.min()) if vals.numel() else 0.0,
        fired=fired,
        n_dead=n_dead,
    )


def dense_reference_loss(params: dict[str, torch.Tensor], x: torch.Tensor, k: int, *, dead: torch.Tensor | None = None,
                         aux_coef: float = 0.0, k_aux: int = 0) -> torch.Tensor:
    """The same loss with dense tensors and autograd (for tests; slow)."""
    W_enc, b_enc, W_dec, b_dec = params["W_enc"], params["b_enc"], params["W_dec"], params["b_dec"]
    B = x.shape[0]
    pre = (x - b_dec) @ W_enc.t() + b_enc
    acts = pre.relu().reshape(-1)
    top = acts.topk(k * B)
    z = torch.zeros_like(acts).scatter(0, top.indices, top.values).reshape(pre.shape)
    x_hat = z @ W_dec + b_dec
    loss = (x_hat - x).pow(2).sum() / B
    if aux_coef > 0 and dead is not None and int(dead.sum()) > 0:
        ka = min(k_aux, int(dead.sum()))
        masked = torch.where(dead[None], pre, torch.full_like(pre, -torch.inf))
        a = masked.topk(ka, dim=1)
        za = torch.zeros_like(pre).scatter(1, a.indices, a.values)
        e = (x - x_hat).detach()
        loss = loss + aux_coef * (za @ W_dec - e).pow(2).sum() / B
    return loss
