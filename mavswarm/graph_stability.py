"""Stability figures of a many-follower formation, computed through the structure of its neighbour graph.

:func:`mavswarm.stability.analyze_axes` works on the dense :math:`2n \\times 2n`
matrices of :math:`\\dot e = M_1 e + M_2 e(t-\\tau)`: fine for the paper's two
followers, minutes for a hundred (every frequency of every sweep is a dense
eigenvalue problem or SVD of size 2n). :func:`analyze_formation_axes` gives the
same report in a fraction of a second by using what the matrices of the
paper's law are (:func:`mavswarm.control.error_matrices`):

* **Blocks.** Follower i's row couples only to itself and to the followers it
  listens to. Ordering the strongly connected components of that "listens to"
  graph so that every follower comes after those it listens to makes
  :math:`sI - M_1 - M_2 e^{-s\\tau}` block lower triangular, one diagonal block
  (the component's :math:`\\delta` and :math:`z`) per component. Its
  determinant is the product of the blocks': the characteristic roots, the
  exact constant-delay margin and the rightmost root at the requirement are
  those of the blocks (min / max over them), exactly. Identical blocks are
  computed once (under the nearest-neighbour rule of :mod:`mavswarm.formations`
  there are a handful: single followers and mutual pairs).
* **The certified time-varying bound.** With :math:`\\dot\\delta = -z` and
  :math:`M_2` acting on z alone (:math:`B_2 = M_2[z, z]`),
  :math:`s(sI-A)^{-1}M_2` has the non-zero columns
  :math:`[-s;\\ s^2] \\otimes P(s)^{-1}B_2` with
  :math:`P(s) = s^2 I - sA_{zz} + A_{z\\delta}` (n × n), so
  :math:`\\sigma_{\\max} = \\omega\\sqrt{1+\\omega^2}\\,\\sigma_{\\max}(P(j\\omega)^{-1}B_2)`:
  the same H∞ norm from n × n problems, solved level by level of the block
  order, on a frequency grid that holds every characteristic frequency of
  :math:`A = M_1 + M_2` (the blocks' eigenvalues) so that every resonance is
  sampled; the exact :math:`\\sigma_{\\max}` is computed only where a cheap upper
  bound says it could be the grid's largest, and the peak is refined by
  Brent's method.
* **Corollary 1** needs the whole Lyapunov solution C (dense); the block
  order makes :math:`A^T` block upper triangular, so a real Schur form per
  block and LAPACK's triangular Sylvester solver give it without the dense
  Schur decomposition (:func:`block_lyapunov_c`).

An axis whose matrices equal the other's (the same gains on x and y) is
computed once.

A formation whose graph is a single component (the paper's triangle, any
all-to-all formation) goes through :func:`mavswarm.stability.analyze_axes`
unchanged, so its figures are exactly those of the dense analysis.

Pure: arrays in, numbers out.
"""

from __future__ import annotations

import math
from graphlib import TopologicalSorter

import numpy as np

from .stability import (
    DelayMargin,
    StabilityReport,
    analyze_axes,
    constant_delay_margin,
    corollary1_bound,
    is_hurwitz,
    rightmost_root,
    time_varying_delay_bound,
)

__all__ = [
    "formation_structure",
    "follower_blocks",
    "block_delay_margin",
    "block_rightmost_root",
    "block_eigenvalues",
    "formation_eigenvalues",
    "block_lyapunov_c",
    "block_corollary1_bound",
    "reduced_time_varying_bound",
    "analyze_formation_axes",
]


def formation_structure(m1: np.ndarray, m2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(A_zdelta, A_zz, B2)`` when (M1, M2) have the form of the paper's law, else None.

    The form: ``e = [delta, z]``, ``d/dt delta = -z`` (M1's top rows ``[0, -I]``), and M2 non-zero only
    in its z-z block. ``A = M1 + M2``.
    """
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    if m1.ndim != 2 or m1.shape != m2.shape or m1.shape[0] != m1.shape[1] or m1.shape[0] % 2:
        return None
    n = m1.shape[0] // 2
    if (np.any(m1[:n, :n]) or not np.array_equal(m1[:n, n:], -np.eye(n)) or np.any(m2[:n])
            or np.any(m2[:, :n])):
        return None
    a = m1 + m2
    return a[n:, :n], a[n:, n:], m2[n:, n:]


def follower_blocks(m1: np.ndarray, m2: np.ndarray) -> list[np.ndarray] | None:
    """The strongly connected components of the followers' coupling, each after those it depends on.

    Follower i depends on j when its row of M1 or M2 has a non-zero in j's delta or z column.

    Returns
    -------
    list of ndarray of int, or None
        Follower indices per block (ascending within a block), in an order that makes the system block
        lower triangular; None when the matrices are not of the paper's form.
    """
    st = formation_structure(m1, m2)
    if st is None:
        return None
    kz, cz, b2 = st
    dep = (kz != 0) | (cz != 0) | (b2 != 0)
    np.fill_diagonal(dep, False)
    ncomp, labels = strong_components(dep)
    members = [np.nonzero(labels == c)[0] for c in range(ncomp)]
    ts: TopologicalSorter = TopologicalSorter()
    for c in range(ncomp):  # insertion in order of the lowest member: a deterministic order
        rows = members[c]
        deps = set(labels[np.nonzero(dep[rows].any(axis=0))[0]].tolist()) - {c}
        ts.add(c, *sorted(deps))
    order = list(ts.static_order())
    return [members[c] for c in order]


def strong_components(dep: np.ndarray) -> tuple[int, np.ndarray]:
    """The strongly connected components of the directed graph ``dep`` (``dep[i, j]``: an edge i -> j).

    Returns ``(count, labels)``, the components numbered in order of their lowest member. Warshall's
    transitive closure, one vectorised step per vertex: O(n^3) bit operations, 15 ms for the largest
    fleet (250), and no scipy.sparse to import when a config is loaded (0.4 s of a CLI's start-up).
    ``tests/test_graph_stability.py`` holds it to :func:`scipy.sparse.csgraph.connected_components`.
    """
    dep = np.asarray(dep, bool)
    n = dep.shape[0]
    reach = dep | np.eye(n, dtype=bool)
    for k in range(n):
        reach |= reach[:, k:k + 1] & reach[k:k + 1, :]
    mutual = reach & reach.T
    labels = np.full(n, -1, dtype=np.intp)
    count = 0
    for i in range(n):
        if labels[i] < 0:
            labels[mutual[i]] = count
            count += 1
    return count, labels


def _state_index(block: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([block, n + block])


def _unique_blocks(m1: np.ndarray, m2: np.ndarray, blocks: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The blocks' (M1_b, M2_b) (principal sub-matrices on their delta and z states), each distinct one once."""
    n = m1.shape[0] // 2
    seen: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    for b in blocks:
        idx = _state_index(b, n)
        b1, b2 = m1[np.ix_(idx, idx)], m2[np.ix_(idx, idx)]
        key = bytes(str(b1.shape), "ascii") + b1.tobytes() + b2.tobytes()
        seen.setdefault(key, (b1, b2))
    return list(seen.values())


def block_eigenvalues(m1: np.ndarray, m2: np.ndarray, blocks: list[np.ndarray]) -> np.ndarray:
    """Eigenvalues of M1 + M2 (every distinct block's, once)."""
    return np.concatenate([np.linalg.eigvals(b1 + b2) for b1, b2 in _unique_blocks(m1, m2, blocks)])


def formation_eigenvalues(m1: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """Eigenvalues of M1 + M2: by blocks when the graph has several (:func:`block_eigenvalues`), else dense.

    The distinct blocks' eigenvalues once each: the same set as ``eigvals(M1 + M2)``, multiplicities aside.
    """
    blocks = follower_blocks(m1, m2)
    if blocks is None or len(blocks) <= 1:
        return np.linalg.eigvals(np.asarray(m1, float) + np.asarray(m2, float))
    return block_eigenvalues(m1, m2, blocks)


def _block_perm(blocks: list[np.ndarray], n: int) -> np.ndarray:
    return np.concatenate([_state_index(b, n) for b in blocks])


def block_lyapunov_c(m1: np.ndarray, m2: np.ndarray, blocks: list[np.ndarray]) -> np.ndarray:
    """:func:`mavswarm.stability.lyapunov_c` (:math:`C A + A^T C = -I`, :math:`A = M_1 + M_2`) by blocks.

    In the block order :math:`A^T` is block upper triangular; a real Schur form of each diagonal block
    (small) makes it quasi-triangular as a whole, and LAPACK's ``dtrsyl`` solves the triangular
    equation: Bartels-Stewart without the dense Schur decomposition.

    Raises
    ------
    ValueError
        When M1 + M2 is not Hurwitz.
    """
    from scipy.linalg import schur  # scipy where it is used: a CLI that loads a config never imports it
    from scipy.linalg.lapack import dtrsyl

    a = np.asarray(m1, float) + np.asarray(m2, float)
    big_n = a.shape[0]
    if not np.max(block_eigenvalues(m1, m2, blocks).real) < 0:
        raise ValueError("M1 + M2 is not Hurwitz: the formation is unstable even without delay")
    perm = _block_perm(blocks, big_n // 2)
    u = a[np.ix_(perm, perm)].T  # block upper triangular
    q = np.zeros_like(u)
    spans = []
    schurs: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}  # identical blocks share their Schur forms
    k = 0
    for b in blocks:
        m = 2 * len(b)
        ub = u[k:k + m, k:k + m]
        key = bytes(str(m), "ascii") + ub.tobytes()
        if key not in schurs:
            schurs[key] = schur(ub, output="real")
        q[k:k + m, k:k + m] = schurs[key][1]
        spans.append((k, m, schurs[key][0]))
        k += m
    t = q.T @ u @ q
    for k, m, tb in spans:  # exactly quasi-triangular: the Schur forms on the diagonal, zeros below
        t[k:k + m, k:k + m] = tb
        t[k + m:, k:k + m] = 0.0
    y, scale, info = dtrsyl(t, t, -np.eye(big_n), trana="N", tranb="T", isgn=1)
    if info < 0:  # pragma: no cover - argument error
        raise ValueError(f"dtrsyl: illegal argument {-info}")
    cp = q @ (y / scale) @ q.T
    c = np.empty_like(cp)
    c[np.ix_(perm, perm)] = cp
    return 0.5 * (c + c.T)


def block_corollary1_bound(m1: np.ndarray, m2: np.ndarray, k: float, blocks: list[np.ndarray]) -> float:
    """:func:`mavswarm.stability.corollary1_bound` with :math:`C` from :func:`block_lyapunov_c`."""
    if not k > 1.0:
        raise ValueError(f"Corollary 1 needs k > 1, got {k}")
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    c = block_lyapunov_c(m1, m2, blocks)
    cm2 = c @ m2
    x = cm2 @ m1 @ m1.T @ cm2.T + cm2 @ m2 @ m2.T @ cm2.T + 2.0 * k * np.eye(m1.shape[0])
    return float(1.0 / np.linalg.eigvalsh(0.5 * (x + x.T)).max())


def block_delay_margin(m1: np.ndarray, m2: np.ndarray, blocks: list[np.ndarray], n_omega: int = 1500) -> DelayMargin:
    """The exact constant-delay margin: the smallest of the blocks' (:func:`constant_delay_margin` each).

    ``min_z_modulus`` is the smallest over the blocks' sweeps (a block whose M2 is zero — a follower
    whose neighbours are all in earlier blocks — has no delayed term of its own: ``inf``).
    """
    best: DelayMargin | None = None
    min_z = math.inf
    for b1, b2 in _unique_blocks(m1, m2, blocks):
        if not np.any(b2):
            if not is_hurwitz(b1):
                return DelayMargin(0.0, 0.0, float("nan"))
            continue
        dm = constant_delay_margin(b1, b2, n_omega)
        if dm.margin_s == 0.0 and math.isnan(dm.min_z_modulus):
            return dm  # unstable without delay
        min_z = min(min_z, dm.min_z_modulus)
        if best is None or dm.margin_s < best.margin_s:
            best = dm
    if best is None:
        return DelayMargin(math.inf, math.nan, math.inf)
    return DelayMargin(best.margin_s, best.crossing_omega_rad_s, min_z)


def block_rightmost_root(m1: np.ndarray, m2: np.ndarray, blocks: list[np.ndarray], tau_s: float) -> complex:
    """The rightmost characteristic root at the constant delay ``tau_s``: the rightmost of the blocks'."""
    roots = [rightmost_root(b1, b2, tau_s) if np.any(b2) else complex(rightmost_root(b1, b2, 0.0))
             for b1, b2 in _unique_blocks(m1, m2, blocks)]
    return max(roots, key=lambda r: (r.real, r.imag))


class _ReducedLoop:
    """:math:`\\sigma_{\\max}(s(sI-A)^{-1}M_2)` at many frequencies through :math:`P(s)^{-1}B_2` (module
    docstring), solved by blocks: level by level of the block order (a level's blocks listen only to
    earlier levels), all frequencies and all blocks of one size at once."""

    def __init__(self, kz: np.ndarray, cz: np.ndarray, b2: np.ndarray, blocks: list[np.ndarray]):
        n = kz.shape[0]
        self.n = n
        self.kz, self.cz = kz, cz
        self.cols = np.nonzero(np.any(b2 != 0, axis=0))[0]
        self.b2c = b2[:, self.cols].astype(complex)
        label = np.empty(n, int)
        for c, b in enumerate(blocks):
            label[b] = c
        dep = (kz != 0) | (cz != 0)
        np.fill_diagonal(dep, False)
        level = np.zeros(len(blocks), int)
        for c, b in enumerate(blocks):  # blocks come after those they depend on
            srcs = np.unique(label[np.nonzero(dep[b].any(axis=0))[0]])
            srcs = srcs[srcs != c]
            level[c] = 1 + level[srcs].max() if srcs.size else 0
        self.groups = []
        for lv in range(int(level.max()) + 1 if len(blocks) else 0):
            by_size: dict[int, list[np.ndarray]] = {}
            for c in np.nonzero(level == lv)[0]:
                by_size.setdefault(len(blocks[c]), []).append(blocks[c])
            for m, bs in sorted(by_size.items()):
                mem = np.array(bs, int)  # (nb, m)
                rows = mem.ravel()
                same = label[rows][:, None] == label[None, :]
                off = dep[rows] & ~same
                er, ec = np.nonzero(off)  # er: position in rows (sorted), ec: follower index
                self.groups.append((
                    mem, kz[mem[:, :, None], mem[:, None, :]], cz[mem[:, :, None], mem[:, None, :]],
                    er, ec, kz[rows[er], ec], cz[rows[er], ec],
                ))

    def x_of(self, w: np.ndarray) -> np.ndarray:
        """:math:`P(j\\omega)^{-1}B_2` (its non-zero columns), shape (len(w), n, r)."""
        s = 1j * np.asarray(w, float)
        f = s.size
        r = self.cols.size
        if f <= 4:  # a few frequencies (the peak's refinement): one dense n x n solve beats the levels' loop
            p = (s * s)[:, None, None] * np.eye(self.n) - s[:, None, None] * self.cz + self.kz
            return np.linalg.solve(p, np.broadcast_to(self.b2c, (f,) + self.b2c.shape))
        x = np.zeros((f, self.n, r), complex)
        for mem, kbb, cbb, er, ec, ek, ecz in self.groups:
            nb, m = mem.shape
            rhs = np.array(np.broadcast_to(self.b2c[mem.ravel()], (f, nb * m, r)))
            if er.size:
                contrib = (ek[None, :] - s[:, None] * ecz[None, :])[:, :, None] * x[:, ec, :]
                starts = np.r_[0, np.nonzero(np.diff(er))[0] + 1]
                rhs[:, er[starts], :] -= np.add.reduceat(contrib, starts, axis=1)
            ss = s[:, None, None, None]
            pbb = (ss * ss) * np.eye(m) - ss * cbb[None] + kbb[None]  # (f, nb, m, m)
            rhs = rhs.reshape(f, nb, m, r)
            sol = rhs / pbb if m == 1 else np.linalg.solve(pbb, rhs)
            x[:, mem.ravel(), :] = sol.reshape(f, nb * m, r)
        return x

    def _chunks(self, ws: np.ndarray):
        step = max(1, int(2e6 // max(1, self.n * max(self.n, self.cols.size))))  # bounded memory
        for i in range(0, ws.size, step):
            w = ws[i:i + step]
            yield w, w * np.sqrt(1.0 + w * w), self.x_of(w)

    def sigma(self, ws: np.ndarray) -> np.ndarray:
        """:math:`\\sigma_{\\max}(j\\omega\\,(j\\omega I - A)^{-1} M_2)` per frequency."""
        out = []
        for _, scale, x in self._chunks(np.asarray(ws, float)):
            gram = (np.conj(np.swapaxes(x, 1, 2)) @ x) if x.shape[2] <= x.shape[1] \
                else (x @ np.conj(np.swapaxes(x, 1, 2)))
            out.append(scale * np.sqrt(np.maximum(np.linalg.eigvalsh(gram)[:, -1], 0.0)))
        return np.concatenate(out) if out else np.zeros(0)

    def bounds(self, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cheap (upper, lower) bounds of :meth:`sigma`: :math:`\\sqrt{\\|X\\|_1\\|X\\|_\\infty}` and the
        largest column norm."""
        up, lo = [], []
        for _, scale, x in self._chunks(np.asarray(ws, float)):
            ax = np.abs(x)
            up.append(scale * np.sqrt(ax.sum(axis=1).max(axis=1) * ax.sum(axis=2).max(axis=1)))
            lo.append(scale * np.sqrt((ax * ax).sum(axis=1).max(axis=1)))
        return np.concatenate(up), np.concatenate(lo)

    def sigma_on_grid(self, ws: np.ndarray, batch: int = 8) -> np.ndarray:
        """:meth:`sigma` where it can be the grid's largest, a lower bound of it elsewhere.

        Exact values are computed in decreasing order of the upper bound until the next upper bound is
        below the best exact value: the grid's largest value and where it is are those of :meth:`sigma`.
        A single frequency is always exact.
        """
        ws = np.asarray(ws, float)
        if ws.size <= batch:
            return self.sigma(ws)
        up, out = self.bounds(ws)
        best = out.max()
        for k in range(0, ws.size, batch):
            idx = np.argsort(-up, kind="stable")[k:k + batch]
            idx = idx[up[idx] >= best]
            if not idx.size:
                break
            out[idx] = self.sigma(ws[idx])
            best = max(best, float(out[idx].max()))
        return out


def reduced_time_varying_bound(m1: np.ndarray, m2: np.ndarray, blocks: list[np.ndarray] | None = None,
                               per_decade: int = 20, maxiter: int = 60) -> float:
    """The certified bound of :func:`mavswarm.stability.time_varying_delay_bound`, from n × n problems.

    :math:`\\|s(sI-A)^{-1}M_2\\|_\\infty` with
    :math:`\\sigma_{\\max}(j\\omega) = \\omega\\sqrt{1+\\omega^2}\\,\\sigma_{\\max}(P(j\\omega)^{-1}B_2)`
    (module docstring), :math:`P^{-1}B_2` solved by the ``blocks`` (default:
    :func:`follower_blocks`). Swept over 0, ``per_decade`` log-spaced frequencies per decade on
    [1e-3, 1e4] rad/s and every characteristic frequency ``|Im p|`` and ``|p|`` of A's eigenvalues p
    (so no resonance falls between grid points), the peak refined by Brent's method (at most ``maxiter`` steps); the
    value at infinity, :math:`\\sigma_{\\max}(B_2)`, is included. Returns ``1 / norm`` (0 when A is
    not Hurwitz).

    Raises
    ------
    ValueError
        When the matrices are not of the paper's form (:func:`formation_structure`).
    """
    st = formation_structure(m1, m2)
    if st is None:
        raise ValueError("the matrices are not of the paper's form (d delta/dt = -z, M2 on z only)")
    m1 = np.asarray(m1, float)
    m2 = np.asarray(m2, float)
    blocks = follower_blocks(m1, m2) if blocks is None else blocks
    poles = block_eigenvalues(m1, m2, blocks)
    if poles.size and not np.max(poles.real) < 0:
        return 0.0
    loop = _ReducedLoop(*st, blocks)
    if not loop.cols.size:
        return math.inf  # no delayed term at all
    inf_val = float(np.linalg.norm(st[2], 2))
    char = np.concatenate([np.abs(poles.imag), np.abs(poles)])
    char = char[(char > 1e-3) & (char < 1e4)]
    grid = np.unique(np.round(np.concatenate([[0.0], np.logspace(-3, 4, 7 * per_decade + 1), char]), 12))
    sv = loop.sigma_on_grid(grid)
    i = int(np.argmax(sv))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    peak = float(sv[i])
    if hi > lo:  # Brent's method between the grid points beside the largest value
        from scipy.optimize import minimize_scalar

        res = minimize_scalar(lambda w: -float(loop.sigma(np.array([w]))[0]), bounds=(lo, hi),
                              method="bounded", options={"xatol": 1e-10 * hi, "maxiter": maxiter})
        peak = max(peak, -float(res.fun))
    norm = max(peak, inf_val)
    return 0.0 if not math.isfinite(norm) or norm <= 0 else 1.0 / norm


def _same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    return a[0].shape == b[0].shape and np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def analyze_formation_axes(
    axes: dict[str, tuple[np.ndarray, np.ndarray]],
    printed: dict[str, tuple[np.ndarray, np.ndarray]] | None,
    k: float,
    requirement_s: float,
) -> StabilityReport:
    """:func:`mavswarm.stability.analyze_axes`, by blocks when the neighbour graph has more than one.

    Parameters and result as for :func:`~mavswarm.stability.analyze_axes`. With one strongly connected
    block (or matrices not of the paper's form) it *is* that function; otherwise the margin and the
    rightmost root come from the blocks and the time-varying bound from
    :func:`reduced_time_varying_bound` (module docstring); an axis equal to the other is computed once.
    """
    blocks = {a: follower_blocks(*axes[a]) for a in ("x", "y")}
    if any(b is None or len(b) <= 1 for b in blocks.values()):
        return analyze_axes(axes, printed, k, requirement_s)
    per: dict[str, tuple] = {}
    for a in ("x", "y"):
        if a == "y" and _same(axes["x"], axes["y"]):
            per["y"] = per["x"]
            continue
        m1, m2 = axes[a]
        bl = blocks[a]
        per[a] = (
            block_corollary1_bound(m1, m2, k, bl),
            block_delay_margin(m1, m2, bl),
            reduced_time_varying_bound(m1, m2, bl),
            block_rightmost_root(m1, m2, bl, requirement_s),
        )
    if printed is not None:  # exists for two followers only, which are one block or two singletons
        px = corollary1_bound(*printed["x"], k)
        py = corollary1_bound(*printed["y"], k)
        tvp = min(time_varying_delay_bound(*printed[a]) for a in ("x", "y"))
    else:
        px = py = tvp = float("nan")
    worst = min((per[a][1] for a in ("x", "y")), key=lambda m: m.margin_s)
    root = max((per[a][3] for a in ("x", "y")), key=lambda r: r.real)
    return StabilityReport(
        corollary1_x_s=per["x"][0],
        corollary1_y_s=per["y"][0],
        corollary1_printed_x_s=px,
        corollary1_printed_y_s=py,
        constant_delay_margin_s=worst.margin_s,
        crossing_omega_rad_s=worst.crossing_omega_rad_s,
        min_z_modulus=min(per[a][1].min_z_modulus for a in ("x", "y")),
        time_varying_bound_s=min(per[a][2] for a in ("x", "y")),
        time_varying_bound_printed_s=tvp,
        rightmost_root_at_requirement=root,
        requirement_s=requirement_s,
    )
