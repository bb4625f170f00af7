"""Class boundaries that follow the scan's own colour edges: a graph cut on the triangle graph.

The per-triangle prior (hcdata.body.garment) says roughly where each class is; the scan's
albedo says where the colour changes. One multi-label energy over the scan triangles joins them:

- unary: keeping the prior's class costs nothing; taking another class ``c`` costs
  ``area * (base + d_c / band)``, with ``d_c`` the distance from the triangle to the nearest
  triangle the prior gave ``c`` (so a class can only grow into its neighbourhood) and ``base``
  higher where the prior was sure (the worn/skin score far from its threshold). Classes farther
  than ``reach`` are not allowed at all.
- pairwise (contrast-sensitive Potts): two triangles sharing an edge and taking different classes
  pay ``length * strength * (exp(-dE^2 / (2 sigma^2)) + floor)``, with dE the CIE Lab distance of
  their albedos: cutting along a colour edge is nearly free, cutting through flat colour is not.

alpha-expansion (hcdata.body.graphcut) finds the labelling; a boundary then moves from the body
part seam to the nearest strong colour edge within a few centimetres (the hem, the collar, the
hairline, the top of the shoe) and jagged seams straighten. Triangles the prior left undecided
(far off the body) take the class that dominates their colour region (``fill_far``). Lengths are normalized units
(the scan's longest half-extent = 1). Deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcdata.classes import CLASS_ID as C, IGNORE
from hcdata.geometry import triangle_areas

from .graphcut import FORBID, alpha_expansion


@dataclass(frozen=True)
class RegionParams:
    band: float = 0.03  # growing this far into another class's neighbourhood costs one unit
    reach: float = 0.12  # a class farther than this from a triangle is not allowed there
    link: float = 6.0  # Lab distance that links two triangles into one colour region
    region_weight: float = 1.0  # the distance cost shrinks by this times the region's share
    far_dominant: float = 0.7  # an undecided triangle joins a class this dominant in its region
    piece_share: float = 0.5  # a mesh piece under this share of the surface counts as a region
    base: float = 0.2  # the cost of any class change, per unit area
    sure_weight: float = 0.5  # + this per unit of |score - threshold| (skin <-> worn changes)
    strength: float = 0.06  # Potts weight per unit of boundary length (an area: unary units)
    sigma: float = 6.0  # Lab distance at which an edge counts as a colour edge
    floor: float = 0.02  # weight left on the strongest colour edge
    max_cycles: int = 4
    cell: float = 0.004  # grid of the class distances (about 4.6 mm at 1.75 m)
    max_nodes: int = 60_000  # a denser scan is cut on cells of the surface (``_coarsen``)


def triangle_edges(faces: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E×2 triangle pairs sharing a mesh edge, E edge lengths) over welded ``faces``; an edge
    shared by more than two triangles links them in a chain (each pair once)."""
    f = np.asarray(faces, np.int64)
    F = len(f)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e.sort(1)
    tri = np.tile(np.arange(F), 3)
    order = np.lexsort((tri, e[:, 1], e[:, 0]))
    e, tri = e[order], tri[order]
    same = np.all(e[1:] == e[:-1], axis=1) & (tri[1:] != tri[:-1])
    pairs = np.stack([tri[:-1][same], tri[1:][same]], 1)
    ends = e[:-1][same]
    length = np.linalg.norm(vertices[ends[:, 0]] - vertices[ends[:, 1]], axis=1)
    return pairs, length


def colour_regions(n: int, pairs: np.ndarray, lab: np.ndarray, link: float) -> np.ndarray:
    """Region id per triangle: connected components of the edges whose Lab distance < link."""
    from scipy import sparse
    from scipy.sparse.csgraph import connected_components

    e = pairs[np.linalg.norm(lab[pairs[:, 0]] - lab[pairs[:, 1]], axis=1) < link]
    g = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def region_shares(region: np.ndarray, k_of: np.ndarray, area: np.ndarray, K: int) -> np.ndarray:
    """F×K: the area share of each class in each triangle's colour region."""
    R = int(region.max()) + 1
    acc = np.zeros((R, K))
    np.add.at(acc, (region, k_of), area)
    acc /= np.maximum(acc.sum(1, keepdims=True), 1e-30)
    return acc[region]


def grow_along_colour(seed: np.ndarray, can: np.ndarray, lab: np.ndarray, pairs: np.ndarray,
                      link: float, through: np.ndarray | None = None) -> np.ndarray:
    """F bool: the ``can`` triangles reached from ``seed`` over triangle edges of Lab distance
    < ``link`` whose both ends are ``seed``, ``can`` or ``through`` (links that are not taken)."""
    node = seed | can if through is None else seed | can | through
    dE = np.linalg.norm(lab[pairs[:, 0]] - lab[pairs[:, 1]], axis=1)
    comp = colour_regions(len(seed), pairs[node[pairs[:, 0]] & node[pairs[:, 1]] & (dE < link)],
                          np.zeros((len(seed), 1)), np.inf)
    return can & np.isin(comp, np.unique(comp[seed]))


def mesh_pieces(n: int, pairs: np.ndarray) -> np.ndarray:
    """Piece id per triangle: the connected components of the triangle graph."""
    return colour_regions(n, pairs, np.zeros((n, 1)), np.inf)


def decide_pieces(labels: np.ndarray, pairs: np.ndarray, area: np.ndarray, worn: np.ndarray,
                  piece_share: float = 0.5, dominant: float = 0.6, worn_share: float = 0.9,
                  piece: np.ndarray | None = None) -> np.ndarray:
    """A separate piece of surface (no edge to the rest: a garment modelled as its own mesh)
    smaller than ``piece_share`` of the scan, at least ``worn_share`` of whose area has ``worn``
    classes, takes the class holding at least ``dominant`` of its area: a garment is one region. One-piece
    scans (photogrammetry) are never touched. ``piece``: ``mesh_pieces`` where the caller has it."""
    out = np.asarray(labels, np.uint8).copy()
    piece = mesh_pieces(len(out), pairs) if piece is None else piece
    total = float(area.sum())
    order = np.argsort(piece, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(piece[order]) != 0])
    for m in np.split(order, starts[1:]):
        if area[m].sum() >= piece_share * total:
            continue
        acc = np.bincount(out[m], weights=area[m], minlength=256)
        if acc[worn].sum() < worn_share * acc.sum():
            continue
        top = int(acc.argmax())
        if acc[top] >= dominant * acc.sum():
            out[m] = top
    return out


def _class_distances(centre: np.ndarray, labels: np.ndarray, classes: np.ndarray, reach: float,
                     cell: float) -> np.ndarray:
    """F×K distance from each triangle to the nearest triangle of each class (inf past reach),
    on a grid of side ``cell``: queries from, and targets at, the mean centre of each occupied
    cell (per class), so a dense scan costs what its surface area does (error < 2 cells)."""
    from scipy.spatial import cKDTree

    g = np.floor((centre - centre.min(0)) / cell).astype(np.int64)
    _, q = np.unique(g, axis=0, return_inverse=True)
    q = q.reshape(-1)
    nq = int(q.max()) + 1
    qc = np.zeros((nq, 3))
    np.add.at(qc, q, centre)
    qc /= np.bincount(q, minlength=nq)[:, None]
    out = np.full((nq, len(classes)), np.inf)
    for k, c in enumerate(classes):
        sel = labels == c
        cq = np.unique(q[sel])
        tc = np.zeros((nq, 3))
        np.add.at(tc, q[sel], centre[sel])
        tc = tc[cq] / np.bincount(q[sel], minlength=nq)[cq][:, None]
        out[:, k], _ = cKDTree(tc).query(qc, k=1, distance_upper_bound=reach)
        out[cq, k] = 0.0  # a cell holding the class is at distance 0 from it
    return out[q]


def follow_colour(labels: np.ndarray, vertices: np.ndarray, faces: np.ndarray, lab: np.ndarray,
                  sure: np.ndarray, swap_sure: np.ndarray, params: RegionParams | None = None,
                  details: dict | None = None,
                  edges: tuple[np.ndarray, np.ndarray] | None = None,
                  piece: np.ndarray | None = None) -> np.ndarray:
    """Labels (F uint8, 255 allowed) moved onto the scan's colour edges by one graph cut.
    ``faces`` are welded (their adjacency is the graph); ``lab`` F×3 albedo in Lab; ``sure`` F
    >= 0: how sure the prior was (|score - threshold|), charged on changes where
    ``swap_sure(init_class, new_class)`` (K×K bool over the classes present) is set. ``edges``:
    ``triangle_edges(faces, vertices)`` and ``piece`` ``mesh_pieces`` where the caller has them."""
    p = params or RegionParams()
    labels = np.asarray(labels, np.uint8)
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    centre = v[f].mean(1)
    area = triangle_areas(v, f)
    classes = np.unique(labels)
    if len(classes) < 2:
        return labels.copy()
    k_of = np.searchsorted(classes, labels)
    dist = _class_distances(centre, labels, classes, p.reach, p.cell)
    pairs, length = triangle_edges(f, v) if edges is None else edges
    region = colour_regions(len(f), pairs, lab, p.link)
    share = region_shares(region, k_of, area, len(classes))
    # a separate piece of surface (a garment modelled as its own mesh) is one object too
    piece = mesh_pieces(len(f), pairs) if piece is None else piece
    piece_area = np.bincount(piece, weights=area)
    small = piece_area[piece] < p.piece_share * area.sum()
    if small.any():
        share[small] = np.maximum(share[small], region_shares(piece, k_of, area, len(classes))[small])
    sw = swap_sure[k_of]  # F×K
    with np.errstate(invalid="ignore"):  # out of reach (inf) in a region all of that class
        cost = (p.base + dist / p.band * (1.0 - p.region_weight * share)
                + np.where(sw, p.sure_weight * np.asarray(sure)[:, None], 0.0))
    cost[np.isnan(cost)] = np.inf
    cost[:, classes == IGNORE] = np.inf  # nothing becomes undecided
    cost[np.arange(len(f)), k_of] = 0.0
    dE = np.linalg.norm(lab[pairs[:, 0]] - lab[pairs[:, 1]], axis=1)
    w = length * p.strength * (np.exp(-dE ** 2 / (2 * p.sigma ** 2)) + p.floor)
    with np.errstate(invalid="ignore"):  # inf x 0 on a degenerate triangle: NaN, forbidden below as inf is
        ua = cost * area[:, None]  # unary per triangle (inf: not allowed)
    wa = w
    node = np.arange(len(f))
    if len(f) > p.max_nodes:  # dense scan: cut on ~max_nodes cells (same class, ~h x h of surface)
        node, ua, pairs_n, wa = _coarsen(centre, area, k_of, ua, pairs, w, p.max_nodes)
        first = np.zeros(int(node.max()) + 1, np.int64)
        first[node[::-1]] = np.arange(len(node))[::-1]
        init = k_of[first]
    else:
        pairs_n, init = pairs, k_of
    # integers: one unit of cost on a node of median area ~ 100
    node_area = np.bincount(node, weights=area)
    scale = 100.0 / max(float(np.median(node_area[node_area > 0])) if (node_area > 0).any() else 1.0, 1e-12)
    unary = np.full(ua.shape, FORBID, np.int64)
    ok = np.isfinite(ua)
    unary[ok] = np.minimum(np.round(ua[ok] * scale), FORBID - 1)
    unary[np.arange(len(init)), init] = 0
    weights = np.round(wa * scale).astype(np.int64)
    out_k = alpha_expansion(unary, pairs_n, weights, init=init, max_cycles=p.max_cycles)[node]
    if details is not None:
        details.update(pairs=pairs, edge_weights=weights)
    return fill_far(classes[out_k].astype(np.uint8), region, area, p.far_dominant)


def _coarsen(centre: np.ndarray, area: np.ndarray, k_of: np.ndarray, ua: np.ndarray, pairs: np.ndarray,
             w: np.ndarray, max_nodes: int):
    """Cells of a voxel grid (side h, about max_nodes cells over the surface), split by the
    prior's class: (cell per triangle, summed unaries, cell pairs, summed weights). The energy of
    any labelling that is constant on cells is the same on both graphs, so the cut is exact among
    those; boundaries then follow colour edges to within a cell."""
    h = np.sqrt(float(area.sum()) / max_nodes)
    g = np.floor((centre - centre.min(0)) / h).astype(np.int64)
    key = np.stack([g[:, 0], g[:, 1], g[:, 2], k_of], 1)
    _, node = np.unique(key, axis=0, return_inverse=True)
    node = node.reshape(-1)
    n = int(node.max()) + 1
    un = np.zeros((n, ua.shape[1]))
    with np.errstate(invalid="ignore"):
        np.add.at(un, node, ua)  # inf stays inf: a label one triangle may not take, the cell may not
    a, b = node[pairs[:, 0]], node[pairs[:, 1]]
    keep = a != b
    lo, hi = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
    pk, inv = np.unique(lo * n + hi, return_inverse=True)
    wn = np.bincount(inv.reshape(-1), weights=w[keep])
    return node, un, np.stack([pk // n, pk % n], 1), wn


def fill_far(labels: np.ndarray, region: np.ndarray, area: np.ndarray, dominant: float) -> np.ndarray:
    """Undecided triangles (255: far off the body) take the class holding at least ``dominant``
    of the decided area of their colour region: a ponytail continuing the hair, a coat's hem
    continuing the coat. A region of its own colour (a held bag) stays undecided."""
    out = labels.copy()
    far = out == IGNORE
    if not far.any() or far.all():
        return out
    dec = ~far
    acc = np.zeros((int(region.max()) + 1, 256))
    np.add.at(acc, (region[dec], out[dec]), area[dec])
    tot = acc.sum(1)
    top = acc.argmax(1)
    ok = (tot > 0) & (acc[np.arange(len(acc)), top] >= dominant * np.maximum(tot, 1e-30))
    take = far & ok[region]
    out[take] = top[region[take]]
    return out


def shoe_sides(labels: np.ndarray, centre: np.ndarray, pairs: np.ndarray, pelvis: np.ndarray,
               left_dir: np.ndarray) -> np.ndarray:
    """Left/Right_Shoe by the body's side, one side per connected shoe: each connected piece of
    shoe triangles (either side) takes the side its centroid lies on along ``left_dir`` (the
    body's own right-to-left axis) from ``pelvis``. A shoe the body part table split in two, or a
    fit with the legs crossed, keeps one side per shoe."""
    from scipy import sparse
    from scipy.sparse.csgraph import connected_components

    L, R = C["Left_Shoe"], C["Right_Shoe"]
    out = np.asarray(labels, np.uint8).copy()
    shoe = (out == L) | (out == R)
    if not shoe.any():
        return out
    e = pairs[shoe[pairs[:, 0]] & shoe[pairs[:, 1]]]
    n = len(out)
    comp = connected_components(sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                directed=False)[1]
    idx = np.flatnonzero(shoe)
    side = (centre[idx] - pelvis) @ left_dir
    c = comp[idx]
    acc = np.zeros(int(c.max()) + 1)
    np.add.at(acc, c, side)
    out[idx] = np.where(acc[c] > 0, L, R)
    return out
