"""Finite MDPs as sparse successor tables, and the exact operators of the paper (Section II-A).

A :class:`TabularMDP` stores, for every (s, a), at most ``B`` successors ``next_states[s, a, b]``
with probabilities ``probs[s, a, b]`` (SPEC section 1: a Garnet has branching ``B``). Every
operator below takes an optional leading batch dimension (many MDPs of the same shape at once) and
uses only the table: expectations are gathers, ``O(S * A * B)``, and no dense ``S x S`` object is
ever built unless :meth:`TabularMDP.dense_transitions` is called.

Notation follows the paper: ``f*_Q(s) = max_a Q(s, a)``, ``f^pi_Q(s) = sum_a pi(a|s) Q(s, a)``,
``T*_R Q = R + gamma P f*_Q``, ``J* Q = Q - gamma P f*_Q`` (Definition 9), and Theorem 2:
``Q*_{J*Q} = Q``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "TabularMDP",
    "Solution",
    "v_star",
    "v_pi",
    "t_star",
    "t_pi",
    "j_star",
    "j_pi",
    "bellman_residual",
    "policy_evaluation",
    "resolve_method",
    "q_pi",
    "value_iteration",
    "policy_iteration",
    "solve",
    "solve_each",
    "q_star",
    "greedy_tolerance",
    "greedy_set",
    "fast_method",
    "chain_csr",
    "csr_matches_index_add",
    "csr_matvec",
]

EvalMethod = Literal["auto", "dense", "gmres", "richardson", "csr"]

# Below this many states a dense LU solve of (I - gamma P_pi) V = R_pi is cheapest and exact.
_DENSE_MAX_STATES = 256
# Up to this discount the matrix-free fixed-point iteration is the fastest iterative evaluation.
_RICHARDSON_MAX_GAMMA = 0.95


def _as_tensor(x: object, dtype: torch.dtype, device: torch.device | str | None) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(device=device if device is not None else x.device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


class TabularMDP:
    """A finite MDP ``(S, A, P, R, gamma)`` with a sparse, fixed-width successor table.

    Args:
        next_states: ``[*batch, S, A, B]`` integer successor indices.
        probs: ``[*batch, S, A, B]`` their probabilities (rows sum to one; padding slots have 0).
        reward: ``[*batch, S, A]`` reward R(s, a).
        gamma: discount in [0, 1), a float or a ``[*batch]`` tensor.
        device: where the tensors live (default: where ``next_states`` is, or CPU).
        validate: check shapes, ranges and normalisation (on by default; cheap).

    Probabilities and rewards are float64: every exact quantity of the project is.
    """

    def __init__(
        self,
        next_states: Tensor | np.ndarray,
        probs: Tensor | np.ndarray,
        reward: Tensor | np.ndarray,
        gamma: float | Tensor | np.ndarray,
        *,
        device: torch.device | str | None = None,
        validate: bool = True,
    ) -> None:
        self.next_states = _as_tensor(next_states, torch.int64, device)
        device = self.next_states.device
        self.probs = _as_tensor(probs, torch.float64, device)
        self.reward = _as_tensor(reward, torch.float64, device)
        gamma_t = _as_tensor(gamma, torch.float64, device)
        self.gamma = gamma_t.expand(self.batch_shape).clone() if gamma_t.dim() == 0 else gamma_t
        if validate:
            self.validate()

    # ------------------------------------------------------------------ shapes
    @property
    def batch_shape(self) -> torch.Size:
        return self.next_states.shape[:-3]

    @property
    def n_states(self) -> int:
        return self.next_states.shape[-3]

    @property
    def n_actions(self) -> int:
        return self.next_states.shape[-2]

    @property
    def branching(self) -> int:
        return self.next_states.shape[-1]

    @property
    def device(self) -> torch.device:
        return self.next_states.device

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("an unbatched TabularMDP has no len(); check .batch_shape")
        return self.batch_shape[0]

    def __repr__(self) -> str:
        return (
            f"TabularMDP(batch_shape={tuple(self.batch_shape)}, S={self.n_states}, "
            f"A={self.n_actions}, B={self.branching}, device={self.device})"
        )

    def validate(self) -> None:
        """Raise ``ValueError`` with a fix-it message if the table is not a valid MDP."""
        ns, p, r = self.next_states, self.probs, self.reward
        if ns.dim() < 3:
            raise ValueError(
                f"next_states must have shape [*batch, S, A, B], got {tuple(ns.shape)}"
            )
        if p.shape != ns.shape:
            raise ValueError(
                f"probs has shape {tuple(p.shape)} but next_states has {tuple(ns.shape)}; "
                "they must match slot for slot"
            )
        if r.shape != ns.shape[:-1]:
            raise ValueError(
                f"reward must have shape [*batch, S, A] = {tuple(ns.shape[:-1])}, "
                f"got {tuple(r.shape)}"
            )
        if self.gamma.shape != self.batch_shape:
            raise ValueError(
                f"gamma must be a scalar or have the batch shape {tuple(self.batch_shape)}, "
                f"got {tuple(self.gamma.shape)}"
            )
        if ns.numel() and (int(ns.min()) < 0 or int(ns.max()) >= self.n_states):
            raise ValueError(
                f"next_states must lie in [0, {self.n_states - 1}], found values in "
                f"[{int(ns.min())}, {int(ns.max())}]"
            )
        if not torch.isfinite(p).all() or not torch.isfinite(r).all():
            raise ValueError("probs and reward must be finite (found NaN or inf)")
        if (p < 0).any():
            raise ValueError("probs must be non-negative")
        row_err = (p.sum(-1) - 1.0).abs().max().item() if p.numel() else 0.0
        if row_err > 1e-9:
            raise ValueError(
                f"each probs[..., s, a, :] must sum to 1; the worst row is off by {row_err:.3g}"
            )
        if ((self.gamma < 0) | (self.gamma >= 1)).any():
            raise ValueError(f"gamma must lie in [0, 1), got {self.gamma.tolist()}")

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_dense(
        cls,
        transitions: Tensor | np.ndarray,
        reward: Tensor | np.ndarray,
        gamma: float | Tensor,
        *,
        device: torch.device | str | None = None,
    ) -> TabularMDP:
        """Build from a dense ``[*batch, S, A, S]`` kernel (small MDPs, tests)."""
        p = _as_tensor(transitions, torch.float64, device)
        s = p.shape[-1]
        next_states = torch.arange(s, device=p.device).expand(p.shape).contiguous()
        return cls(next_states, p, reward, gamma, device=p.device)

    @staticmethod
    def stack(mdps: Sequence[TabularMDP]) -> TabularMDP:
        """Stack unbatched MDPs of one shape into a batch ``[len(mdps), ...]``."""
        if not mdps:
            raise ValueError("TabularMDP.stack needs at least one MDP")
        shapes = {tuple(m.next_states.shape) for m in mdps}
        if len(shapes) != 1:
            raise ValueError(f"cannot stack MDPs of different shapes: {sorted(shapes)}")
        return TabularMDP(
            torch.stack([m.next_states for m in mdps]),
            torch.stack([m.probs for m in mdps]),
            torch.stack([m.reward for m in mdps]),
            torch.stack([m.gamma for m in mdps]),
            validate=False,
        )

    def __getitem__(self, index: int | slice | Tensor) -> TabularMDP:
        if not self.batch_shape:
            raise TypeError("cannot index an unbatched TabularMDP")
        return TabularMDP(
            self.next_states[index],
            self.probs[index],
            self.reward[index],
            self.gamma[index],
            validate=False,
        )

    def to(self, device: torch.device | str) -> TabularMDP:
        return TabularMDP(
            self.next_states, self.probs, self.reward, self.gamma, device=device, validate=False
        )

    def with_reward(self, reward: Tensor | np.ndarray) -> TabularMDP:
        """The same dynamics with another reward ``[*batch, S, A]``."""
        r = _as_tensor(reward, torch.float64, self.device).expand(self.reward.shape)
        return TabularMDP(self.next_states, self.probs, r, self.gamma, validate=False)

    def dense_transitions(self) -> Tensor:
        """The dense kernel ``P[*batch, s, a, s']``: ``O(S^2 A)`` memory, built only on request."""
        out = torch.zeros(
            (*self.batch_shape, self.n_states, self.n_actions, self.n_states),
            dtype=self.probs.dtype,
            device=self.device,
        )
        return out.scatter_add_(-1, self.next_states, self.probs)

    # ----------------------------------------------------------- expectations
    def _gamma_sa(self, like: Tensor) -> Tensor:
        return self.gamma.to(like.dtype).reshape(*self.batch_shape, 1, 1)

    def expect(self, v: Tensor) -> Tensor:
        """``(P v)(s, a) = sum_b probs[s, a, b] v[next_states[s, a, b]]``.

        ``v`` is ``[*batch, S]``; an unbatched MDP also accepts extra leading dimensions
        (many value functions at once), and a batched one accepts a shared ``[S]``.
        """
        return _gather_expect(v, self.next_states, self.probs, self.batch_shape)

    def reward_or(self, reward: Tensor | None) -> Tensor:
        return self.reward if reward is None else reward


def _gather_expect(v: Tensor, index: Tensor, weight: Tensor, batch_shape: torch.Size) -> Tensor:
    """Sum over the last axis of ``weight * v[index]``, batched over ``batch_shape``."""
    weight = weight.to(v.dtype)
    if not batch_shape:
        return (v[..., index] * weight).sum(-1)
    if v.dim() == 1:
        v = v.expand(*batch_shape, v.shape[0])
    if v.shape[: len(batch_shape)] != batch_shape or v.dim() != len(batch_shape) + 1:
        raise ValueError(
            f"a batched MDP (batch {tuple(batch_shape)}) needs values of shape "
            f"{(*batch_shape, 'S')}, got {tuple(v.shape)}"
        )
    n = math.prod(batch_shape)
    flat_index = index.reshape(n, -1)
    vals = v.reshape(n, -1).gather(1, flat_index).reshape(index.shape)
    return (vals * weight).sum(-1)


# --------------------------------------------------------------------------- operators (Def. 9)
def v_star(q: Tensor) -> Tensor:
    """``f*_Q(s) = max_a Q(s, a)``."""
    return q.amax(-1)


def v_pi(q: Tensor, policy: Tensor) -> Tensor:
    """``f^pi_Q(s) = sum_a pi(a|s) Q(s, a)``; ``policy`` is ``[..., S, A]`` probabilities."""
    return (policy.to(q.dtype) * q).sum(-1)


def t_star(mdp: TabularMDP, q: Tensor, reward: Tensor | None = None) -> Tensor:
    """Optimal Bellman operator ``T*_R Q = R + gamma P f*_Q``."""
    r = mdp.reward_or(reward).to(q.dtype)
    return r + mdp._gamma_sa(q) * mdp.expect(v_star(q))


def t_pi(mdp: TabularMDP, q: Tensor, policy: Tensor, reward: Tensor | None = None) -> Tensor:
    """Policy Bellman operator ``T^pi_R Q = R + gamma P f^pi_Q``."""
    r = mdp.reward_or(reward).to(q.dtype)
    return r + mdp._gamma_sa(q) * mdp.expect(v_pi(q, policy))


def j_star(mdp: TabularMDP, q: Tensor) -> Tensor:
    """Inverse optimal Bellman operator, Eq. (9): ``J*Q = Q - gamma P f*_Q``.

    Differentiable in ``q`` (autograd flows through the max like a subgradient), which is what
    RCAL's exact penalty ``mean |J*Q|`` needs.
    """
    return q - mdp._gamma_sa(q) * mdp.expect(v_star(q))


def j_pi(mdp: TabularMDP, q: Tensor, policy: Tensor) -> Tensor:
    """Inverse policy Bellman operator, Eq. (10): ``J^pi Q = Q - gamma P f^pi_Q``."""
    return q - mdp._gamma_sa(q) * mdp.expect(v_pi(q, policy))


def bellman_residual(mdp: TabularMDP, q: Tensor, reward: Tensor | None = None) -> Tensor:
    """``max_{s,a} |T*_R Q - Q|`` per MDP (``[*batch]``): zero exactly at ``Q = Q*_R``."""
    return (t_star(mdp, q, reward) - q).abs().amax(dim=(-2, -1))


# --------------------------------------------------------------------------- evaluation
def _policy_table(mdp: TabularMDP, policy: Tensor) -> tuple[Tensor, Tensor]:
    """Successor table of the Markov chain ``P_pi``: ``(index, weight)`` of shape ``[*, S, K]``.

    For a deterministic policy K = B (a gather of the chosen action's successors); otherwise
    K = A * B with weights ``pi(a|s) p(s'|s, a)``.
    """
    policy = policy.to(torch.float64)
    s, a, b = mdp.n_states, mdp.n_actions, mdp.branching
    ns = mdp.next_states.expand(*policy.shape[:-2], s, a, b) if not mdp.batch_shape else None
    ns = mdp.next_states if ns is None else ns
    probs = mdp.probs.expand(ns.shape)
    if bool(((policy == 0) | (policy == 1)).all()):
        act = policy.argmax(-1, keepdim=True).unsqueeze(-1).expand(*ns.shape[:-2], 1, b)
        return ns.gather(-2, act).squeeze(-2), probs.gather(-2, act).squeeze(-2)
    weight = policy.unsqueeze(-1) * probs
    return ns.reshape(*ns.shape[:-2], a * b), weight.reshape(*weight.shape[:-2], a * b)


def _chain_matvec(index: Tensor, weight: Tensor) -> Callable[[Tensor], Tensor]:
    """``v -> P_pi v`` over flattened ``[n, S]`` values."""
    n = index.shape[0]
    flat = index.reshape(n, -1)

    if index.numel() <= _SMALL_CHAIN:
        # one small chain (an unbatched d=3 Garnet): a product and a sum over K cost a third
        # less than einsum; on a batch einsum's reduction is several times faster (measured)
        def small_matvec(v: Tensor) -> Tensor:
            return (v.gather(1, flat).reshape(index.shape) * weight).sum(-1)

        return small_matvec

    def matvec(v: Tensor) -> Tensor:
        return torch.einsum("nsk,nsk->ns", v.gather(1, flat).reshape(index.shape), weight)

    return matvec


def _hessenberg_lstsq(h: Tensor, beta: Tensor) -> tuple[Tensor, Tensor]:
    """``y = argmin ||beta e1 - H y||`` for a batch of ``[m + 1, m]`` Hessenbergs; also the
    residual norm. Normal equations with a tiny ridge: deterministic on every device (CPU
    lstsq's gelsy is not) and safe for rows that already converged (H = 0). H is well
    conditioned here (cond(I - gamma P) <= (1 + gamma) / (1 - gamma)), and the restarts correct
    what squaring the condition number loses."""
    m = h.shape[-1]
    rhs = torch.zeros(h.shape[0], m + 1, 1, dtype=h.dtype, device=h.device)
    rhs[:, 0, 0] = beta
    gram = h.mT @ h
    tiny = torch.finfo(h.dtype).tiny
    ridge = 1e-14 * gram.diagonal(dim1=-2, dim2=-1).amax(-1).clamp_min(tiny)
    eye = torch.eye(m, dtype=h.dtype, device=h.device)
    y = torch.linalg.solve(gram + ridge[:, None, None] * eye, h.mT @ rhs)
    return y.squeeze(-1), (rhs - h @ y).squeeze(-1).norm(dim=-1)


def _gmres(
    apply_a: Callable[[Tensor], Tensor],
    b: Tensor,
    x0: Tensor,
    *,
    tol: float,
    restart: int = 20,
    check_every: int = 5,
    max_restarts: int = 200,
) -> tuple[Tensor, Tensor]:
    """Batched restarted GMRES for ``A x = b`` (rows of ``b`` are independent systems).

    Classical Gram-Schmidt applied twice (CGS2: as stable as modified Gram-Schmidt, but two
    batched matrix products a step instead of a Python loop). Every ``check_every`` steps the
    small least-squares problem is solved and the cycle ends once every row's residual 2-norm
    (an upper bound of its max-norm) is below ``tol``. Returns ``(x, residual_inf)``.
    """
    x = x0.clone()
    n, s = b.shape
    tiny = torch.finfo(b.dtype).tiny
    basis = torch.zeros(n, restart + 1, s, dtype=b.dtype, device=b.device)
    for _ in range(max_restarts):
        r = b - apply_a(x)
        res_inf = r.abs().amax(-1)
        if bool((res_inf <= tol).all()):
            return x, res_inf
        beta = r.norm(dim=-1)
        basis[:, 0] = r / beta.clamp_min(tiny).unsqueeze(-1)
        h = torch.zeros(n, restart + 1, restart, dtype=b.dtype, device=b.device)
        m = restart
        for j in range(restart):
            w = apply_a(basis[:, j])
            v = basis[:, : j + 1]  # [n, j+1, S]
            c1 = (v @ w.unsqueeze(-1)).squeeze(-1)
            w = w - (c1.unsqueeze(-2) @ v).squeeze(-2)
            c2 = (v @ w.unsqueeze(-1)).squeeze(-1)
            w = w - (c2.unsqueeze(-2) @ v).squeeze(-2)
            h[:, : j + 1, j] = c1 + c2
            hn = w.norm(dim=-1)
            h[:, j + 1, j] = hn
            basis[:, j + 1] = w / hn.clamp_min(tiny).unsqueeze(-1)
            if (j + 1) % check_every == 0 and j + 1 < restart:
                _, est = _hessenberg_lstsq(h[:, : j + 2, : j + 1], beta)
                if bool((est <= 0.5 * tol).all()):
                    m = j + 1
                    break
        y, _ = _hessenberg_lstsq(h[:, : m + 1, :m], beta)
        x = x + (y.unsqueeze(-2) @ basis[:, :m]).squeeze(-2)
    r = b - apply_a(x)
    return x, r.abs().amax(-1)


_CHECK_EVERY = 4  # Richardson sweeps between two tests of its stopping bound
_SMALL_CHAIN = 10_000  # successor entries up to which the chain matvec skips einsum


def resolve_method(mdp: TabularMDP, method: EvalMethod = "auto") -> EvalMethod:
    """The evaluation method ``auto`` picks for ``mdp``: dense LU up to 256 states; above, the
    Richardson contraction for gamma <= 0.95 and GMRES for larger discounts (measured by
    ``scripts/bench_solvers.py``: a contraction sweep is cheaper than a Krylov step, and up to
    gamma ~ 0.95 it needs few enough of them)."""
    if method != "auto":
        return method
    if mdp.n_states <= _DENSE_MAX_STATES:
        return "dense"
    return "richardson" if mdp.gamma.max().item() <= _RICHARDSON_MAX_GAMMA else "gmres"


def policy_evaluation(
    mdp: TabularMDP,
    policy: Tensor,
    reward: Tensor | None = None,
    *,
    method: EvalMethod = "auto",
    tol: float = 1e-11,
    x0: Tensor | None = None,
) -> Tensor:
    """Exact ``V^pi_R = (I - gamma P_pi)^{-1} R_pi``, ``[*batch, S]``.

    ``method``: ``dense`` (LU solve of the ``S x S`` system; small S only), ``gmres`` (batched
    Krylov solve over the sparse table, residual below ``tol``), ``richardson`` (the fixed point
    iteration ``V <- R_pi + gamma P_pi V``, stopped with the a-posteriori bound
    ``gamma/(1-gamma) ||V_k - V_{k-1}|| <= tol``), ``csr`` (the same iteration and stopping rule
    with a scipy CSR matrix on CPU, about 2.5 times faster on a d=3 Garnet; it rounds
    differently, so its values agree with ``richardson``'s to ``tol``, not bit for bit; torch's
    ``richardson`` on other devices), or ``auto`` (dense up to 256 states; above, Richardson for
    gamma <= 0.95, else GMRES). ``auto`` never picks ``csr``: it returns the values every stored
    result was computed with, bit for bit. The exact solves whose Q only matters through its
    greedy sets pick it (:func:`fast_method`).
    """
    r = mdp.reward_or(reward).to(torch.float64)
    policy = policy.to(torch.float64)
    r_pi = (policy * r).sum(-1)
    index, weight = _policy_table(mdp, policy)
    out_shape = r_pi.shape
    s = mdp.n_states
    extra = r_pi.dim() - 1 - len(mdp.batch_shape)
    gamma = mdp.gamma.reshape((*mdp.batch_shape, *([1] * extra)))
    gamma = gamma.expand(out_shape[:-1]).reshape(-1, 1)
    method = resolve_method(mdp, method)
    index = index.expand(*out_shape, index.shape[-1]).reshape(-1, s, index.shape[-1])
    weight = weight.expand(index.shape[:-1] + weight.shape[-1:]).reshape(index.shape)
    b = r_pi.reshape(-1, s)
    if method == "dense":
        p_pi = torch.zeros(b.shape[0], s, s, dtype=torch.float64, device=b.device)
        p_pi.scatter_add_(-1, index, weight)
        eye = torch.eye(s, dtype=torch.float64, device=b.device)
        v = torch.linalg.solve(eye - gamma.unsqueeze(-1) * p_pi, b)
        return v.reshape(out_shape)
    matvec = _chain_matvec(index, weight)
    v = torch.zeros_like(b) if x0 is None else x0.to(torch.float64).reshape(b.shape).clone()
    if method == "gmres":
        v, res = _gmres(lambda x: x - gamma * matvec(x), b, v, tol=tol * (1 - gamma.max().item()))
        if bool((res <= tol).all()):
            return v.reshape(out_shape)
        # GMRES stagnated (not seen on Garnets): finish with the contraction, which always converges
        method = "richardson"
    if method == "csr" and b.device.type == "cpu":
        return _csr_richardson(index, weight, b, gamma, v, tol).reshape(out_shape)
    if method not in ("richardson", "csr"):
        raise ValueError(f"unknown method {method!r}; use auto, dense, gmres, richardson or csr")
    g = gamma.max().item()
    bound = tol * (1 - g) / max(g, 1e-300)
    # the a-posteriori bound needs two consecutive iterates: test it every CHECK_EVERY sweeps
    # (a sweep costs about as much as the test, so this halves the time of an evaluation)
    for it in range(1, 100_001):
        v_new = torch.addcmul(b, gamma, matvec(v))
        if it % _CHECK_EVERY == 0 and (v_new - v).abs().amax().item() <= bound:
            v = v_new
            break
        v = v_new
    return v.reshape(out_shape)


def fast_method(mdp: TabularMDP) -> EvalMethod:
    """The evaluation method of the exact solves that only need Q* to the SPEC tolerance (its
    greedy sets): ``csr`` where ``auto`` would pick ``richardson`` on CPU, else ``auto``."""
    if mdp.device.type == "cpu" and resolve_method(mdp) == "richardson":
        return "csr"
    return "auto"


def chain_csr(index: Tensor, weight: Tensor, *, transpose: bool = False) -> Any:
    """The chain ``P_pi`` of a successor table ``(index, weight)`` ``[S, K]`` (CPU) as a scipy CSR
    matrix, duplicate successors kept as separate entries.

    ``transpose=True`` gives ``P_pi^T`` with every row's entries in the order of the flattened
    table (a stable sort), so that ``P_pi^T @ y`` adds ``weight[s, k] * y[s]`` into row
    ``index[s, k]`` in exactly the order of ``zeros.index_add_(0, index.flatten(), (weight *
    y[:, None]).flatten())``: the same floating-point sums (checked by
    :func:`csr_matches_index_add`). scipy comes with scikit-learn; it is imported on first use.
    """
    import scipy.sparse as sp  # type: ignore[import-untyped]

    s, k = index.shape
    idx = index.detach().cpu().numpy().reshape(-1)
    w = weight.detach().cpu().numpy().astype(np.float64, copy=False).reshape(-1)
    if not transpose:
        indptr = np.arange(0, s * k + 1, k, dtype=np.int64)
        return sp.csr_matrix((w, idx, indptr), shape=(s, s))
    order = np.argsort(idx, kind="stable")
    indptr = np.zeros(s + 1, dtype=np.int64)
    np.cumsum(np.bincount(idx, minlength=s), out=indptr[1:])
    return sp.csr_matrix((w[order], order // k, indptr), shape=(s, s))


def csr_matvec(m: Any) -> Callable[[np.ndarray], np.ndarray]:
    """``x -> m @ x`` for float64 vectors, calling scipy's compiled kernel directly where this
    scipy has it (``m @ x`` spends two thirds of a 5,000-entry product in its dispatch); the
    same kernel, hence the same sums, as ``m @ x``."""
    try:
        from scipy.sparse._sparsetools import (  # type: ignore[import-untyped]
            csr_matvec as kernel,
        )
    except ImportError:  # pragma: no cover - a scipy without the private module
        return lambda x: m @ x
    n_row, n_col = m.shape
    indptr, indices, data = m.indptr, m.indices, m.data

    def matvec(x: np.ndarray) -> np.ndarray:
        out = np.zeros(n_row)
        kernel(n_row, n_col, indptr, indices, data, x, out)
        return out

    return matvec


@lru_cache(maxsize=1)
def csr_matches_index_add() -> bool:
    """Whether scipy's CSR product sums like torch's ``index_add_`` on this machine (sequential,
    unfused): checked once on a random chain with duplicate successors. Where it does not, the
    callers keep their torch loops."""
    gen = torch.Generator().manual_seed(0)
    s, k = 97, 9
    index = torch.randint(0, s, (s, k), generator=gen)
    index[:, 1] = index[:, 0]  # duplicates, as a Garnet's padding slots make
    weight = torch.rand(s, k, generator=gen, dtype=torch.float64)
    y = torch.rand(s, generator=gen, dtype=torch.float64) * 10.0 ** torch.randint(-6, 3, (s,))
    want = torch.zeros(s, dtype=torch.float64).index_add_(
        0, index.reshape(-1), (weight * y[:, None]).reshape(-1)
    )
    pt = chain_csr(index, weight, transpose=True)
    got, via = pt @ y.numpy(), csr_matvec(pt)(y.numpy())
    return bool(np.array_equal(want.numpy(), got) and np.array_equal(want.numpy(), via))


def _csr_richardson(
    index: Tensor, weight: Tensor, b: Tensor, gamma: Tensor, v: Tensor, tol: float
) -> Tensor:
    """``richardson`` (same sweeps, same stopping rule) with one block-diagonal CSR matrix for
    the ``n`` chains ``[n, S, K]``: a sparse product and two vector operations a sweep."""
    n, s, k = index.shape
    offset = (torch.arange(n, device=index.device) * s).reshape(n, 1, 1)
    p = csr_matvec(chain_csr((index + offset).reshape(n * s, k), weight.reshape(n * s, k)))
    bb = b.detach().cpu().numpy().reshape(-1)
    gv = np.repeat(gamma.detach().cpu().numpy().reshape(-1), s)
    x = v.detach().cpu().numpy().reshape(-1).copy()
    g = float(gamma.max())
    bound = tol * (1 - g) / max(g, 1e-300)
    for it in range(1, 100_001):
        x_new = bb + gv * p(x)
        if it % _CHECK_EVERY == 0 and float(np.abs(x_new - x).max()) <= bound:
            x = x_new
            break
        x = x_new
    return torch.from_numpy(x).to(b.device).reshape(n, s)


def _csr_richardson_each(
    index: Tensor, weight: Tensor, b: Tensor, gamma: Tensor, v: Tensor, tol: float
) -> Tensor:
    """:func:`_csr_richardson` with its stopping rule applied to each chain alone: chain ``i``'s
    values are those of ``_csr_richardson`` on chain ``i`` by itself, bit for bit (a row of the
    block-diagonal product sums that row's entries only, in their order; the other operations
    are elementwise). A chain that has stopped leaves the matrix."""
    n, s, k = index.shape
    g = float(gamma.max())
    bound = tol * (1 - g) / max(g, 1e-300)
    idx_np = index.detach().cpu()
    w_np = weight.detach().cpu()
    bb_all = b.detach().cpu().numpy().reshape(n, s)
    gv_all = gamma.detach().cpu().numpy().reshape(-1)
    out = np.empty((n, s))
    active = np.arange(n)
    x = v.detach().cpu().numpy().reshape(n, s).copy()

    def program(members: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray]:
        m = len(members)
        sel = torch.from_numpy(members)
        offset = (torch.arange(m) * s).reshape(m, 1, 1)
        chain = chain_csr((idx_np[sel] + offset).reshape(m * s, k), w_np[sel].reshape(m * s, k))
        return csr_matvec(chain), bb_all[members].reshape(-1), np.repeat(gv_all[members], s)

    p, bb, gv = program(active)
    flat = x.reshape(-1)
    for it in range(1, 100_001):
        flat_new = bb + gv * p(flat)
        if it % _CHECK_EVERY == 0:
            step = np.abs(flat_new - flat).reshape(len(active), s).max(-1)
            done = step <= bound
            if done.any():
                rows = flat_new.reshape(len(active), s)
                out[active[done]] = rows[done]
                if done.all():
                    break
                active = active[~done]
                flat_new = rows[~done].reshape(-1)
                p, bb, gv = program(active)
        flat = flat_new
    else:  # pragma: no cover - the contraction always stops
        out[active] = flat.reshape(len(active), s)
    return torch.from_numpy(out).to(b.device)


def _evaluate_each(
    mdp: TabularMDP, policy: Tensor, r: Tensor, method: EvalMethod, tol: float, x0: Tensor
) -> Tensor:
    """:func:`policy_evaluation` of ``n`` policies ``[n, S, A]`` (rewards ``[n, S, A]``, start
    values ``[n, S]``) of an unbatched ``mdp``, each as if evaluated alone (``dense`` or CPU
    ``csr``)."""
    if method == "dense":
        return policy_evaluation(mdp, policy, r, method="dense")
    r_pi = (policy * r).sum(-1)
    index, weight = _policy_table(mdp, policy)
    gamma = mdp.gamma.reshape(1, 1).expand(r_pi.shape[0], 1).to(torch.float64)
    return _csr_richardson_each(index, weight, r_pi, gamma, x0.to(torch.float64), tol)


def solve_each(
    mdp: TabularMDP,
    rewards: Tensor,
    *,
    init: Sequence[Tensor | None] | None = None,
    method: EvalMethod = "auto",
    tol: float = 1e-11,
    loose_tol: float = 1e-6,
    max_iter: int = 1_000,
) -> list[Solution]:
    """``[solve(mdp, rewards[i], init=init[i], method=method) for i]``, the same solutions bit
    for bit, computed in lockstep: the policy evaluations of the problems still iterating run
    as one batched program (dense LU, or the CPU ``csr`` sweeps with each chain's own stopping
    rule), and each problem keeps its own policy, tolerance and iteration count, as
    :func:`policy_iteration` does for it alone. Other evaluation methods loop over the
    problems. ``mdp`` is unbatched; ``rewards`` is ``[n, S, A]``."""
    if mdp.batch_shape:
        raise ValueError("solve_each takes one MDP and many rewards; loop over mdp[i]")
    r = rewards.to(torch.float64)
    if r.dim() != 3 or tuple(r.shape[1:]) != (mdp.n_states, mdp.n_actions):
        raise ValueError(
            f"rewards must be [n, S, A] with S, A = {mdp.n_states}, {mdp.n_actions}, got "
            f"{tuple(r.shape)}"
        )
    n, s, a = r.shape
    inits: list[Tensor | None] = [None] * n if init is None else list(init)
    if len(inits) != n:
        raise ValueError(f"init needs one entry per reward: {len(inits)} for {n}")
    resolved = resolve_method(mdp, method)
    lockstep = resolved == "dense" or (resolved == "csr" and r.device.type == "cpu")
    if not lockstep or n == 1:
        return [
            policy_iteration(
                mdp,
                r[i],
                method=method,
                tol=tol,
                loose_tol=loose_tol,
                max_iter=max_iter,
                init=inits[i],
            )
            for i in range(n)
        ]
    act = torch.zeros(n, s, dtype=torch.int64, device=r.device)
    for i, start in enumerate(inits):
        if start is not None:
            start = start.to(device=r.device, dtype=torch.int64)
            if bool(((start < 0) | (start >= a)).any()):
                lo, hi = int(start.min()), int(start.max())
                raise ValueError(f"init must hold actions in [0, {a}), got {lo}..{hi}")
            act[i] = start.expand(s)
    v = torch.zeros(n, s, dtype=torch.float64, device=r.device)
    eval_tol = [max(tol, loose_tol)] * n
    its = [0] * n
    out: list[Solution | None] = [None] * n
    pending = list(range(n))
    while pending:
        # the problems evaluated at one tolerance run together
        for t in sorted({eval_tol[i] for i in pending}, reverse=True):
            group = [i for i in pending if eval_tol[i] == t]
            sel = torch.tensor(group, device=r.device)
            for i in group:
                its[i] += 1
                if its[i] > max_iter:
                    raise RuntimeError(
                        f"policy iteration did not converge in {max_iter} iterations"
                    )
            pi = torch.nn.functional.one_hot(act[sel], a).to(torch.float64)
            vg = _evaluate_each(mdp, pi, r[sel], resolved, t, v[sel])
            v[sel] = vg
            q = r[sel] + mdp._gamma_sa(vg) * mdp.expect(vg)
            q_cur = q.gather(-1, act[sel].unsqueeze(-1)).squeeze(-1)
            best_val, best = q.max(-1)
            margin = greedy_tolerance(q).squeeze(-1) + (2 * t if t > tol else 0.0)
            switch = best_val > q_cur + margin
            moved = switch.any(-1).tolist()
            act[sel] = torch.where(switch, best, act[sel])  # a stable problem keeps its policy
            for j, i in enumerate(group):
                if moved[j]:
                    continue
                if t > tol:
                    eval_tol[i] = tol  # stable: confirm it with an exact evaluation
                else:
                    out[i] = Solution(q[j], _first_greedy(q[j]), its[i])
        pending = [i for i in pending if out[i] is None]
    return [sol for sol in out if sol is not None]


def q_pi(
    mdp: TabularMDP,
    policy: Tensor,
    reward: Tensor | None = None,
    *,
    method: EvalMethod = "auto",
    tol: float = 1e-11,
) -> Tensor:
    """``Q^pi_R = R + gamma P V^pi_R``, ``[*batch, S, A]``."""
    v = policy_evaluation(mdp, policy, reward, method=method, tol=tol)
    r = mdp.reward_or(reward).to(torch.float64)
    return r + mdp._gamma_sa(v) * mdp.expect(v)


# --------------------------------------------------------------------------- control
class Solution(NamedTuple):
    """``q``: Q*_R ``[*batch, S, A]``; ``policy``: a deterministic optimal policy ``[*batch, S, A]``
    (one-hot; ties go to the lowest action index); ``iterations``: policy-iteration sweeps."""

    q: Tensor
    policy: Tensor
    iterations: int = 0


def greedy_tolerance(q: Tensor) -> Tensor:
    """SPEC section 5: ``tol = 1e-9 * (1 + max |Q|)`` per Q-function, shape ``[*batch, 1, 1]``."""
    return 1e-9 * (1.0 + q.detach().abs().amax(dim=(-2, -1), keepdim=True))


def greedy_set(q: Tensor, tol: Tensor | float | None = None) -> Tensor:
    """``A*(s) = {a : Q(s, a) >= max_b Q(s, b) - tol}`` as a mask ``[*batch, S, A]``."""
    q = q.detach()
    tol = greedy_tolerance(q) if tol is None else tol
    return q >= q.amax(-1, keepdim=True) - tol


def _first_greedy(q: Tensor) -> Tensor:
    """Lowest action index inside the greedy set, one-hot ``[*, S, A]`` (SPEC section 1)."""
    first = greedy_set(q).to(torch.int8).argmax(-1)
    return torch.nn.functional.one_hot(first, q.shape[-1]).to(torch.float64)


def value_iteration(
    mdp: TabularMDP,
    reward: Tensor | None = None,
    *,
    tol: float = 1e-10,
    max_iter: int = 100_000,
    q0: Tensor | None = None,
) -> Tensor:
    """``Q*_R`` by ``Q <- T*_R Q`` until ``gamma/(1-gamma) ||Q_k - Q_{k-1}||_inf <= tol``."""
    r = mdp.reward_or(reward).to(torch.float64)
    q = torch.zeros_like(r) if q0 is None else q0.to(torch.float64).clone()
    g = mdp.gamma.max().item()
    bound = tol * (1 - g) / max(g, 1e-300)
    for _ in range(max_iter):
        q_new = t_star(mdp, q, r)
        step = (q_new - q).abs().amax().item()
        q = q_new
        if step <= bound:
            return q
    raise RuntimeError(f"value iteration did not reach tol={tol} in {max_iter} sweeps")


def policy_iteration(
    mdp: TabularMDP,
    reward: Tensor | None = None,
    *,
    method: EvalMethod = "auto",
    tol: float = 1e-11,
    loose_tol: float = 1e-6,
    max_iter: int = 1_000,
    init: Tensor | None = None,
) -> Solution:
    """Howard's policy iteration, batched: exact evaluation, greedy improvement.

    ``init`` (actions ``[*batch, S]``, default all 0) is the first policy: Q* is unique, so the
    result depends on it only through the evaluation's rounding (about ``tol``; the greedy sets,
    which use the SPEC tolerance, agree) and the number of iterations does, so a caller solving
    a sequence of close rewards passes the previous solution's ``policy.argmax(-1)``.

    An action is switched only when it beats the current one by more than the SPEC greedy
    tolerance, so floating-point ties cannot make it cycle. While the policy still changes, the
    iterative evaluations stop at ``loose_tol`` and an action is switched only when its gain
    exceeds twice that error bound too (so an inexact sweep never switches on noise); once no
    action switches, the evaluation is tightened to ``tol`` and the check repeated. Converges when
    no state of any MDP in the batch switches under the tight evaluation; the returned Q then has a
    max Bellman residual of order ``tol``.
    """
    r = mdp.reward_or(reward).to(torch.float64)
    s, a = mdp.n_states, mdp.n_actions
    batch = r.shape[:-2]
    if init is None:
        act = torch.zeros(batch + (s,), dtype=torch.int64, device=r.device)
    else:
        act = init.to(device=r.device, dtype=torch.int64).expand(batch + (s,)).clone()
        if bool(((act < 0) | (act >= a)).any()):
            raise ValueError(
                f"init must hold actions in [0, {a}), got {int(act.min())}..{int(act.max())}"
            )
    v: Tensor | None = None
    eval_tol = max(tol, loose_tol)
    for it in range(1, max_iter + 1):
        pi = torch.nn.functional.one_hot(act, a).to(torch.float64)
        v = policy_evaluation(mdp, pi, r, method=method, tol=eval_tol, x0=v)
        q = r + mdp._gamma_sa(v) * mdp.expect(v)
        q_cur = q.gather(-1, act.unsqueeze(-1)).squeeze(-1)
        best_val, best = q.max(-1)
        margin = greedy_tolerance(q).squeeze(-1) + (2 * eval_tol if eval_tol > tol else 0.0)
        switch = best_val > q_cur + margin
        if not bool(switch.any()):
            if eval_tol > tol:
                eval_tol = tol  # the policy looks stable: confirm it with an exact evaluation
                continue
            return Solution(q, _first_greedy(q), it)
        act = torch.where(switch, best, act)
    raise RuntimeError(f"policy iteration did not converge in {max_iter} iterations")


def solve(mdp: TabularMDP, reward: Tensor | None = None, **kwargs: object) -> Solution:
    """``(Q*_R, pi*_R)`` for every MDP of the batch; ``reward`` defaults to ``mdp.reward``.

    Exact: policy iteration with exact evaluation, max Bellman residual far below 1e-8.
    ``reward`` may carry extra leading dimensions for an unbatched MDP (many rewards at once).
    """
    return policy_iteration(mdp, reward, **kwargs)  # type: ignore[arg-type]


def q_star(mdp: TabularMDP, reward: Tensor | None = None) -> Tensor:
    """``Q*_R``, ``[*batch, S, A]``."""
    return solve(mdp, reward).q
