"""Multi-label graph cut on a graph of triangles: alpha-expansion over an exact s-t min cut.

Energy over labels ``x`` (one per node):

    E(x) = sum_p U[p, x_p] + sum_(p,q) w_pq * [x_p != x_q]          (Potts, w_pq >= 0)

``U`` and ``w`` are integers (the caller scales and rounds); a cost of ``FORBID`` or more marks a
label a node may not take. Each expansion move (Boykov, Veksler & Zabih 2001) solves "keep your
label or switch to alpha" exactly as one min cut, with the binary construction of Kolmogorov &
Zabih (2004); the cut is scipy's max flow (Dinic, BSD licence: no extra dependency). Nodes that
may not take alpha are fixed, and their pairwise terms fold into their neighbours' unaries, so a
move on a label that lives on a few hundred triangles solves a graph of that size. Moves repeat
in label order until a full cycle lowers nothing (a move is skipped while nothing it depends
on changed since it last found nothing): a local minimum within a factor 2 of the
optimum for Potts, exact for two labels. Deterministic: no randomness, fixed label order.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order, maximum_flow

FORBID = 1 << 22  # a unary at or above this: the label is not allowed there
_CAP_MAX = (1 << 31) - 1


def energy(labels: np.ndarray, unary: np.ndarray, edges: np.ndarray, weights: np.ndarray) -> int:
    """E(labels) as defined above (an int)."""
    labels = np.asarray(labels, np.int64)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    u = int(unary[np.arange(len(labels)), labels].astype(np.int64).sum())
    if len(edges) == 0:
        return u
    return u + int(np.asarray(weights, np.int64)[labels[edges[:, 0]] != labels[edges[:, 1]]].sum())


def _min_cut(n: int, src_cap: np.ndarray, snk_cap: np.ndarray, ei: np.ndarray, ej: np.ndarray,
             ecap: np.ndarray) -> np.ndarray:
    """Nodes on the sink side of a minimum s-t cut (bool, n). Costs: src_cap[p] is paid when p is
    on the sink side, snk_cap[p] when on the source side, ecap when ei is source-side and ej
    sink-side. All capacities are non-negative ints."""
    s, t = n, n + 1
    nodes = np.arange(n)
    rows = np.concatenate([np.full(n, s), nodes, ei])
    cols = np.concatenate([nodes, np.full(n, t), ej])
    cap = np.concatenate([src_cap, snk_cap, ecap]).astype(np.int64)
    keep = cap > 0
    rows, cols, cap = rows[keep], cols[keep], cap[keep]
    # scipy adds the reverse edges itself; its flow matrix holds both directions (antisymmetric)
    m = sparse.coo_matrix((cap, (rows, cols)), shape=(n + 2, n + 2)).tocsr()  # sums duplicates
    if m.nnz and m.data.max() > _CAP_MAX:
        raise ValueError("graph cut capacities overflow int32: scale the energy down")
    m = m.astype(np.int32)
    m.sort_indices()
    res = maximum_flow(m, s, t, method="dinic")
    flow = res.flow.tocsr() if hasattr(res, "flow") else res.residual.tocsr()
    residual = (m.astype(np.int64) - flow.astype(np.int64)).tocsr()
    residual.data = (residual.data > 0).astype(np.int8)
    residual.eliminate_zeros()
    reach = breadth_first_order(residual, s, directed=True, return_predecessors=False)
    sink_side = np.ones(n + 2, bool)
    sink_side[reach] = False
    return sink_side[:n]


def expand(labels: np.ndarray, alpha: int, unary: np.ndarray, edges: np.ndarray,
           weights: np.ndarray) -> np.ndarray:
    """The best labelling reachable from ``labels`` by letting any node switch to ``alpha``."""
    labels = np.asarray(labels, np.int64)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    n = len(labels)
    free = (unary[:, alpha] < FORBID) & (labels != alpha)
    if not free.any():
        return labels
    idx = np.full(n, -1, np.int64)
    fv = np.flatnonzero(free)
    idx[fv] = np.arange(len(fv))
    m = len(fv)
    # x_p = 1 (sink side) = take alpha; x_p = 0 keeps labels[p]
    c1 = unary[fv, alpha].astype(np.int64)  # cost of x=1
    c0 = unary[fv, labels[fv]].astype(np.int64)  # cost of x=0
    w = np.asarray(weights, np.int64)
    p, q = edges[:, 0], edges[:, 1]
    fp, fq = free[p], free[q]
    # one node free, the other fixed at its label l: cost w*[l_free_choice != l]
    for a, b, fa, fb in ((p, q, fp, fq), (q, p, fq, fp)):
        sel = fa & ~fb
        ia, lb, ww = idx[a[sel]], labels[b[sel]], w[sel]
        np.add.at(c0, ia, ww * (labels[a[sel]] != lb))
        np.add.at(c1, ia, ww * (alpha != lb))
    both = fp & fq
    ip, iq, ww = idx[p[both]], idx[q[both]], w[both]
    lp, lq = labels[p[both]], labels[q[both]]
    A = ww * (lp != lq)  # (0,0)
    B = ww * (lp != alpha)  # (0,1): p keeps, q takes alpha
    Cc = ww * (alpha != lq)  # (1,0)
    # D = (1,1) = 0.  E = A + (C-A) x_p + (D-C) x_q + (B+C-A-D)(1-x_p) x_q
    np.add.at(c1, ip, Cc - A)
    np.add.at(c1, iq, -Cc)
    lam = B + Cc - A  # >= 0 for Potts (triangle inequality)
    # linear unary a*x -> source cap a (a >= 0) or sink cap -a (a < 0), after taking the minimum
    lin = c1 - c0
    src = np.maximum(lin, 0)
    snk = np.maximum(-lin, 0)
    sink_side = _min_cut(m, src, snk, ip, iq, lam)
    out = labels.copy()
    out[fv[sink_side]] = alpha
    return out


def alpha_expansion(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray,
                    init: np.ndarray | None = None, max_cycles: int = 5,
                    labels_order: np.ndarray | None = None) -> np.ndarray:
    """Labels (n, int64) at a local minimum of E under expansion moves. ``unary`` n×K ints,
    ``edges`` E×2 node pairs (each once), ``weights`` E ints >= 0. ``init`` defaults to each
    node's cheapest label."""
    unary = np.asarray(unary, np.int64)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    weights = np.asarray(weights, np.int64)
    if (weights < 0).any():
        raise ValueError("pairwise weights must be >= 0")
    labels = np.argmin(unary, 1) if init is None else np.asarray(init, np.int64).copy()
    best = energy(labels, unary, edges, weights)
    n, K = unary.shape
    order = np.arange(K) if labels_order is None else np.asarray(labels_order)
    allowed = unary < FORBID
    adj = sparse.coo_matrix((np.ones(2 * len(edges), bool), (np.r_[edges[:, 0], edges[:, 1]],
                                                             np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)).tocsr()
    # An expansion move depends only on the labels of the nodes that may take alpha and of their
    # neighbours: one that found nothing stays fruitless until a later move changes one of those.
    dirty = np.ones(K, bool)
    for _ in range(max_cycles):
        improved = False
        for alpha in order:
            if not dirty[alpha]:
                continue
            dirty[alpha] = False
            cand = expand(labels, int(alpha), unary, edges, weights)
            e = energy(cand, unary, edges, weights)
            if e < best:
                ch = np.flatnonzero(cand != labels)
                touched = np.zeros(n, bool)
                touched[ch] = True
                touched[adj[ch].indices] = True
                dirty |= allowed[touched].any(0)
                dirty[alpha] = False  # a move's own result cannot be improved by itself
                labels, best, improved = cand, e, True
        if not improved or not dirty.any():
            break
    return labels
