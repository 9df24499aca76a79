"""Batched segment-versus-prism tests behind `autonomy.world.World`.

A `PrismSet` holds vertical prisms (polygon footprints with holes, each with a height; an
infinite height makes it a plain 2D polygon set, used for shadows and grown obstacles) as flat
numpy edge arrays plus a uniform grid; polygons with many edges spanning several cells are cut
into grid-sized pieces first. A query takes N segments at once (in chunks) and does, all
vectorised:

1. broad phase: the grid cells each segment's 2D projection passes through (row by row, so a
   long diagonal does not pay for its whole bounding box), the pieces listed in those cells,
   the segment clipped to each piece's height band, and a box test against the piece;
2. narrow phase: the piece's edges whose boxes meet the segment's box, in one pass: a proper
   crossing of an edge means the segment enters the interior; with no crossing and no near
   contact the segment lies wholly on one side of the boundary, so it is inside only if the
   piece's box holds it all, and then one point test (its midpoint) decides;
3. pairs whose answer hinges on a near contact (an endpoint of an edge or of the segment closer
   than `CONTACT_TOL_M` to the other's line) are decided exactly by GEOS (shapely
   `relate_pattern` against the parent polygon), so grazing contacts follow one rule and the
   fast path never guesses.

Batches of a few segments skip numpy for a plain-Python loop over the nearby parents with
GEOS's prepared predicates (`_one_blocked`), which has far less fixed cost per call.

Semantics: a segment is blocked when it meets the open interior of a prism; touching a vertex,
running along a wall or skimming a roof does not block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

# Below this distance (metres) between an edge's endpoint and a segment's line (or the other
# way round) the fast float test is not trusted and GEOS decides. Far above float rounding at
# city coordinates (~1e-12 m) and far below any building feature.
CONTACT_TOL_M = 1e-6

# Polygons with more edges than this that span several cells are cut into grid-sized pieces,
# sized for about _EDGES_PER_CELL edges per cell; the cell count is capped so a huge, sparse
# extent does not allocate a huge grid.
_CHOP_MIN_EDGES = 32
_EDGES_PER_CELL = 8.0
_MAX_CELLS = 1 << 20
# Up to this many segments per call take the plain-Python path (one GEOS predicate per nearby
# building), unless a segment's box spans more than _SMALL_MAX_CELLS grid cells.
_SMALL_BATCH = 10
_SMALL_MAX_CELLS = 16
# Large batches are cut into chunks of this many segments: the temporaries (a few per edge
# row) then stay in the CPU caches and the allocator reuses them; measured 1.5-3x faster than
# one pass over 200,000 segments.
_CHUNK = 4096
# Up to this many (segment, piece) pairs, candidates come from one box-test matrix, not the grid.
_DENSE_PAIRS = 8192
# Below this many (pair, edge) rows the edge-box cut costs more than it saves.
_CULL_MIN_ROWS = 2048
# Above this many candidate pairs per segment, test every segment's first pair before the rest.
_EARLY_OUT_PAIRS_PER_SEGMENT = 1.5

_INTERIORS_MEET = "T********"  # DE-9IM: the interiors of the two geometries intersect


def polygon_parts(geom) -> list[Polygon]:
    """The non-empty polygons of a (Multi)Polygon or GeometryCollection."""
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    parts: list[Polygon] = []
    for g in getattr(geom, "geoms", []):
        parts.extend(polygon_parts(g))
    return [p for p in parts if p.area > 0.0]


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR expansion: for row counts c, (owner row of each item, item index within its row)."""
    ends = np.cumsum(counts)
    owner = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(int(ends[-1]) if len(ends) else 0) - np.repeat(ends - counts, counts)
    return owner, local


def _edge_count(p: Polygon) -> int:
    return sum(len(r.coords) - 1 for r in (p.exterior, *p.interiors))


def _chop(p: Polygon, cell_m: float, origin: np.ndarray) -> list[Polygon]:
    """A polygon with many edges spanning several cells, cut into grid-aligned tiles (the
    cut lines become extra edges of the pieces); a small or simple one, unchanged."""
    xmin, ymin, xmax, ymax = p.bounds
    if _edge_count(p) <= _CHOP_MIN_EDGES or max(xmax - xmin, ymax - ymin) <= 2.0 * cell_m:
        return [p]
    i0, i1 = math.floor((xmin - origin[0]) / cell_m), math.floor((xmax - origin[0]) / cell_m)
    j0, j1 = math.floor((ymin - origin[1]) / cell_m), math.floor((ymax - origin[1]) / cell_m)
    gi, gj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1))
    x0 = origin[0] + gi.ravel() * cell_m
    y0 = origin[1] + gj.ravel() * cell_m
    tiles = shapely.box(x0, y0, x0 + cell_m, y0 + cell_m)
    out: list[Polygon] = []
    for g in shapely.intersection(p, tiles):
        out.extend(polygon_parts(g))
    return out


@dataclass(frozen=True, eq=False)
class PrismSet:
    """Immutable edge arrays + grid index for a set of polygons with heights.

    Large polygons with many edges (a merged shadow, a city block of grown obstacles) are cut
    into grid-sized pieces so that a segment only pays for the edges near it; every piece
    remembers its parent polygon, which answers the exact (GEOS) questions."""

    polygons: tuple[Polygon, ...]  # the parents, prepared
    heights_m: np.ndarray          # (B,), np.inf for 2D sets
    parent: np.ndarray             # (P,) parent polygon of each piece
    box: np.ndarray                # (P, 4) piece bounds: xmin, ymin, xmax, ymax
    edge_start: np.ndarray         # (P + 1,) edges of piece k are edge_start[k]:edge_start[k+1]
    edges: np.ndarray              # (5, E): x0, y0, dx, dy, 1 / length (rows contiguous)
    edge_box: np.ndarray           # (4, E): xmin, ymin, xmax, ymax of each edge
    grid_x0_m: float
    grid_y0_m: float
    cell_m: float
    nx: int
    ny: int
    cell_start: np.ndarray         # (nx * ny + 1,) CSR into cell_items
    cell_items: np.ndarray         # piece indices

    # --- construction ----------------------------------------------------------------------
    @classmethod
    def build(cls, polygons, heights_m) -> "PrismSet":
        polys = tuple(polygons)
        heights = np.array(heights_m, dtype=float).reshape(-1)   # own copy: frozen below
        if len(heights) != len(polys):
            raise ValueError("one height per polygon")
        for p in polys:
            shapely.prepare(p)
        if polys:
            bounds = np.array([p.bounds for p in polys], dtype=float)
            lo, hi = bounds[:, :2].min(axis=0), bounds[:, 2:].max(axis=0)
        else:
            lo, hi = np.zeros(2), np.ones(2)
        extent = np.maximum(hi - lo, 1.0)
        area = float(extent[0] * extent[1])
        n_edges = sum(_edge_count(p) for p in polys)
        chop_m = max(math.sqrt(area / max(n_edges / _EDGES_PER_CELL, 1.0)),
                     math.sqrt(area / _MAX_CELLS))
        pieces, parent = [], []
        for k, p in enumerate(polys):
            for piece in _chop(p, chop_m, lo):
                pieces.append(piece)
                parent.append(k)
        parent_a = np.array(parent, dtype=np.int64)
        rows, counts = [], []
        for piece in pieces:
            n = 0
            for ring in (piece.exterior, *piece.interiors):
                c = np.asarray(ring.coords, dtype=float)[:, :2]
                d = np.diff(c, axis=0)
                length = np.hypot(d[:, 0], d[:, 1])
                ok = length > 0.0
                if ok.any():
                    rows.append(np.column_stack([c[:-1][ok], d[ok], 1.0 / length[ok]]))
                    n += int(ok.sum())
            counts.append(n)
        edges = np.concatenate(rows) if rows else np.zeros((0, 5))
        edge_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        ends = edges[:, :2] + edges[:, 2:4]
        edge_box = np.column_stack([np.minimum(edges[:, 0], ends[:, 0]),
                                    np.minimum(edges[:, 1], ends[:, 1]),
                                    np.maximum(edges[:, 0], ends[:, 0]),
                                    np.maximum(edges[:, 1], ends[:, 1])])
        box = (np.array([p.bounds for p in pieces], dtype=float) if pieces
               else np.zeros((0, 4)))
        # Cells about the size of a typical piece, no finer than one piece per cell on
        # average, and not so many that the grid itself dominates memory.
        if pieces:
            typical = float(np.median(np.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])))
        else:
            typical = 1.0
        cell = max(typical, math.sqrt(area / max(len(pieces), 1)), math.sqrt(area / _MAX_CELLS),
                   1e-3)
        nx = int(math.ceil(extent[0] / cell)) + 1
        ny = int(math.ceil(extent[1] / cell)) + 1
        ix0 = np.floor((box[:, 0] - lo[0]) / cell).astype(np.int64)
        ix1 = np.floor((box[:, 2] - lo[0]) / cell).astype(np.int64)
        iy0 = np.floor((box[:, 1] - lo[1]) / cell).astype(np.int64)
        iy1 = np.floor((box[:, 3] - lo[1]) / cell).astype(np.int64)
        cells_list, items_list = [], []
        for k in range(len(pieces)):
            gx, gy = np.meshgrid(np.arange(ix0[k], ix1[k] + 1), np.arange(iy0[k], iy1[k] + 1))
            cid = (gy * nx + gx).ravel()
            cells_list.append(cid)
            items_list.append(np.full(len(cid), k, dtype=np.int64))
        cells = np.concatenate(cells_list) if cells_list else np.zeros(0, np.int64)
        items = np.concatenate(items_list) if items_list else np.zeros(0, np.int64)
        order = np.argsort(cells, kind="stable")
        cell_items = items[order]
        cell_start = np.searchsorted(cells[order], np.arange(nx * ny + 1)).astype(np.int64)
        arrays = [heights, parent_a, box, edge_start, np.ascontiguousarray(edges.T),
                  np.ascontiguousarray(edge_box.T), cell_start, cell_items]
        for a in arrays:
            a.flags.writeable = False      # immutable from the outside, like the World
        heights, parent_a, box, edge_start, edges_t, edge_box_t, cell_start, cell_items = arrays
        return cls(polys, heights, parent_a, box, edge_start, edges_t, edge_box_t,
                   float(lo[0]), float(lo[1]), float(cell), nx, ny, cell_start, cell_items)

    def __len__(self) -> int:
        return len(self.polygons)

    # --- broad phase -----------------------------------------------------------------------
    def _candidates(self, x0, y0, x1, y1) -> tuple[np.ndarray, np.ndarray]:
        """(segment index, piece index) pairs, grouped by segment, that may touch: those whose
        grid cells the 2D segments pass through (may hold duplicates, a piece in two traversed
        cells; they only cost time). For a few segments against a few pieces, every pair's
        boxes instead: one small matrix costs less than walking the grid."""
        if len(x0) * len(self.box) <= _DENSE_PAIRS:
            tol = CONTACT_TOL_M
            b = self._box_t
            hit = (np.minimum(x0, x1)[:, None] - tol <= b[2]) \
                & (np.maximum(x0, x1)[:, None] + tol >= b[0]) \
                & (np.minimum(y0, y1)[:, None] - tol <= b[3]) \
                & (np.maximum(y0, y1)[:, None] + tol >= b[1])
            seg, piece = np.nonzero(hit)
            return seg, piece
        return self._grid_candidates(x0, y0, x1, y1)

    @cached_property
    def _box_t(self) -> np.ndarray:
        return np.ascontiguousarray(self.box.T)

    def _grid_candidates(self, x0, y0, x1, y1) -> tuple[np.ndarray, np.ndarray]:
        c, tol = self.cell_m, CONTACT_TOL_M
        gy0, gx0 = self.grid_y0_m, self.grid_x0_m
        ylo = np.minimum(y0, y1) - tol
        yhi = np.maximum(y0, y1) + tol
        r0 = np.minimum(np.maximum(np.floor((ylo - gy0) / c), 0), self.ny - 1).astype(np.int64)
        r1 = np.minimum(np.maximum(np.floor((yhi - gy0) / c), -1), self.ny - 1).astype(np.int64)
        outside = (yhi < gy0) | (ylo > gy0 + self.ny * c)
        nrows = np.where(outside, 0, np.maximum(r1 - r0 + 1, 0))
        if nrows.max() <= 1:
            # Every segment within one row of cells (the usual short segment): its columns
            # are those of its box, no need to clip it to the row's band.
            seg = np.nonzero(nrows)[0]
            row = r0[seg]
            xlo = np.minimum(x0[seg], x1[seg]) - tol
            xhi = np.maximum(x0[seg], x1[seg]) + tol
        else:
            seg, k = _expand(nrows)
            row = r0[seg] + k
            sx0, sy0, sx1, sy1 = x0[seg], y0[seg], x1[seg], y1[seg]
            dy = sy1 - sy0
            band_lo = gy0 + row * c
            flat = np.abs(dy) < 1e-12
            inv = 1.0 / np.where(flat, 1.0, dy)
            ta = np.where(flat, 0.0, (band_lo - sy0) * inv)
            tb = np.where(flat, 1.0, (band_lo + c - sy0) * inv)
            t_lo = np.minimum(np.maximum(np.minimum(ta, tb), 0.0), 1.0)
            t_hi = np.minimum(np.maximum(np.maximum(ta, tb), 0.0), 1.0)
            xa = sx0 + t_lo * (sx1 - sx0)
            xb = sx0 + t_hi * (sx1 - sx0)
            xlo = np.minimum(xa, xb) - tol
            xhi = np.maximum(xa, xb) + tol
        if len(seg) == 0:
            return seg, seg
        c0 = np.minimum(np.maximum(np.floor((xlo - gx0) / c), 0), self.nx - 1).astype(np.int64)
        c1 = np.minimum(np.maximum(np.floor((xhi - gx0) / c), -1), self.nx - 1).astype(np.int64)
        xout = (xhi < gx0) | (xlo > gx0 + self.nx * c)
        ncols = np.where(xout, 0, np.maximum(c1 - c0 + 1, 0))
        rr, kk = _expand(ncols)
        cell = row[rr] * self.nx + c0[rr] + kk
        seg_c = seg[rr]
        starts = self.cell_start[cell]
        counts = self.cell_start[cell + 1] - starts
        cc, kk2 = _expand(counts)
        poly = self.cell_items[starts[cc] + kk2]
        return seg_c[cc], poly

    # --- queries ---------------------------------------------------------------------------
    def segments_blocked(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(N, 3) endpoints -> True where segment pq meets the open interior of a prism.

        For a finite height h the part of the segment with 0 <= z <= h is tested against the
        footprint; a horizontal segment at z is tested when 0 <= z < h (at z == h it skims
        the roof). A non-finite endpoint gives True (nothing can be said about it)."""
        n = len(p)
        out = np.zeros(n, dtype=bool)
        if n == 0 or len(self.polygons) == 0:
            return out
        if n <= _SMALL_BATCH:
            return np.array([self._one_blocked(*p[i].tolist(), *q[i].tolist())
                             for i in range(n)], dtype=bool)
        if n > _CHUNK:
            for i in range(0, n, _CHUNK):
                out[i:i + _CHUNK] = self.segments_blocked(p[i:i + _CHUNK], q[i:i + _CHUNK])
            return out
        finite = np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1)
        if not finite.all():
            out[~finite] = True
            p = np.where(finite[:, None], p, 0.0)
            q = np.where(finite[:, None], q, 0.0)
        seg, piece = self._candidates(p[:, 0], p[:, 1], q[:, 0], q[:, 1])
        if not finite.all():
            ok = finite[seg]
            seg, piece = seg[ok], piece[ok]
        return self._clip_and_test(out, seg, piece, p, q)

    def _clip_and_test(self, out, seg, piece, p, q) -> np.ndarray:
        if len(seg) == 0:
            return out
        px, py, pz = p[:, 0], p[:, 1], p[:, 2]
        qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
        # Height clip, per pair: parameter range [lo, hi] of s (p + s (q - p)) with z in [0, h].
        h = self._piece_heights[piece]
        dz_s = qz - pz
        level_s = np.abs(dz_s) < 1e-12
        inv_s = 1.0 / np.where(level_s, 1.0, dz_s)
        z0, inv, level, rising = pz[seg], inv_s[seg], level_s[seg], (dz_s > 0.0)[seg]
        s_top = (h - z0) * inv
        s_gnd = -z0 * inv
        lo = np.where(level, 0.0, np.maximum(0.0, np.where(rising, s_gnd, s_top)))
        hi = np.where(level, 1.0, np.minimum(1.0, np.where(rising, s_top, s_gnd)))
        keep = np.where(level, (z0 >= 0.0) & (z0 < h), hi > lo)
        x0s, y0s = px[seg], py[seg]
        ddx, ddy = qx[seg] - x0s, qy[seg] - y0s
        ax, ay = x0s + lo * ddx, y0s + lo * ddy
        bx, by = x0s + hi * ddx, y0s + hi * ddy
        return self._blocked_pairs(out, seg, piece, keep, ax, ay, bx, by)

    def segments_blocked_2d(self, a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
        """(N, 2) endpoints -> True where segment ab meets the open interior of a polygon,
        heights ignored (for the 2D sets: obstacles and shadows at z)."""
        n = len(a_xy)
        out = np.zeros(n, dtype=bool)
        if n == 0 or len(self.polygons) == 0:
            return out
        if n <= _SMALL_BATCH:
            return np.array([self._one_blocked(*a_xy[i].tolist(), 0.0, *b_xy[i].tolist(), 0.0)
                             for i in range(n)], dtype=bool)
        if n > _CHUNK:
            for i in range(0, n, _CHUNK):
                out[i:i + _CHUNK] = self.segments_blocked_2d(a_xy[i:i + _CHUNK],
                                                             b_xy[i:i + _CHUNK])
            return out
        finite = np.isfinite(a_xy).all(axis=1) & np.isfinite(b_xy).all(axis=1)
        if not finite.all():
            out[~finite] = True
            a_xy = np.where(finite[:, None], a_xy, 0.0)
            b_xy = np.where(finite[:, None], b_xy, 0.0)
        seg, piece = self._candidates(a_xy[:, 0], a_xy[:, 1], b_xy[:, 0], b_xy[:, 1])
        if not finite.all():
            ok = finite[seg]
            seg, piece = seg[ok], piece[ok]
        if len(seg) == 0:
            return out
        a, b = a_xy[seg], b_xy[seg]
        keep = np.ones(len(seg), dtype=bool)
        return self._blocked_pairs(out, seg, piece, keep, a[:, 0], a[:, 1], b[:, 0], b[:, 1])

    def _one_blocked(self, px: float, py: float, pz: float,
                     qx: float, qy: float, qz: float) -> bool:
        """One segment, in plain Python over the few nearby pieces (the batched path's float
        test edge by edge, GEOS for near contacts): a batch of a handful would spend more on
        numpy's per-call overhead."""
        if not all(map(math.isfinite, (px, py, pz, qx, qy, qz))):
            return True
        c = self.cell_m
        ix0 = max(0, math.floor((min(px, qx) - CONTACT_TOL_M - self.grid_x0_m) / c))
        ix1 = min(self.nx - 1, math.floor((max(px, qx) + CONTACT_TOL_M - self.grid_x0_m) / c))
        iy0 = max(0, math.floor((min(py, qy) - CONTACT_TOL_M - self.grid_y0_m) / c))
        iy1 = min(self.ny - 1, math.floor((max(py, qy) + CONTACT_TOL_M - self.grid_y0_m) / c))
        if ix1 < ix0 or iy1 < iy0:
            return False
        if (ix1 - ix0 + 1) * (iy1 - iy0 + 1) > _SMALL_MAX_CELLS:
            p = np.array([[px, py, pz]])
            q = np.array([[qx, qy, qz]])
            out = np.zeros(1, dtype=bool)
            seg, piece = self._candidates(p[:, 0], p[:, 1], q[:, 0], q[:, 1])
            return bool(self._clip_and_test(out, seg, piece, p, q)[0])
        pieces = set()
        for iy in range(iy0, iy1 + 1):
            row = iy * self.nx
            lo, hi = self.cell_start[row + ix0], self.cell_start[row + ix1 + 1]
            pieces.update(self.cell_items[lo:hi].tolist())
        dz = qz - pz
        tol = CONTACT_TOL_M
        unsure: set[tuple[int, float, float]] = set()
        for k in sorted(pieces):
            parent = self._piece_parent[k]
            h = self._heights[parent]
            if abs(dz) < 1e-12:
                if not 0.0 <= pz < h:
                    continue
                lo_s, hi_s = 0.0, 1.0
            else:
                s_top, s_gnd = (h - pz) / dz, -pz / dz
                lo_s = max(0.0, s_gnd if dz > 0 else s_top)
                hi_s = min(1.0, s_top if dz > 0 else s_gnd)
                if not hi_s > lo_s:
                    continue
            ax, ay = px + lo_s * (qx - px), py + lo_s * (qy - py)
            bx, by = px + hi_s * (qx - px), py + hi_s * (qy - py)
            x_lo, x_hi, y_lo, y_hi = min(ax, bx), max(ax, bx), min(ay, by), max(ay, by)
            b = self._piece_bounds[k]
            if x_hi < b[0] - tol or x_lo > b[2] + tol or y_hi < b[1] - tol or y_lo > b[3] + tol:
                continue
            # The same float test as the batched path, edge by edge.
            sdx, sdy = bx - ax, by - ay
            length = math.hypot(sdx, sdy)
            ux, uy = (sdx / length, sdy / length) if length >= tol else (1.0, 0.0)
            near = False
            for x0, y0, edx, edy, einv in self._piece_edges[k]:
                rx, ry = x0 - ax, y0 - ay
                d0 = ux * ry - uy * rx
                d1 = d0 + (ux * edy - uy * edx)
                da = (edy * rx - edx * ry) * einv
                db = da + (edx * sdy - edy * sdx) * einv
                if d0 * d1 < 0.0 and da * db < 0.0:
                    return True
                if min(abs(d0), abs(d1), abs(da), abs(db)) <= tol:
                    near = True
            if near:
                unsure.add((parent, lo_s, hi_s))
            elif b[0] <= x_lo and x_hi <= b[2] and b[1] <= y_lo and y_hi <= b[3] \
                    and shapely.contains_xy(self.polygons[parent], 0.5 * (ax + bx),
                                            0.5 * (ay + by)):
                return True
        for parent, lo_s, hi_s in unsure:
            ax, ay = px + lo_s * (qx - px), py + lo_s * (qy - py)
            bx, by = px + hi_s * (qx - px), py + hi_s * (qy - py)
            poly = self.polygons[parent]
            geom = Point(ax, ay) if (ax == bx and ay == by) else LineString([(ax, ay), (bx, by)])
            if poly.intersects(geom) and not poly.touches(geom):
                return True
        return False

    @cached_property
    def _piece_parent(self) -> list[int]:
        return self.parent.tolist()

    @cached_property
    def _piece_bounds(self) -> list[list[float]]:
        return self.box.tolist()

    @cached_property
    def _piece_edges(self) -> list[list[tuple[float, float, float, float, float]]]:
        rows = self.edges.T.tolist()
        starts = self.edge_start.tolist()
        return [[tuple(r) for r in rows[starts[k]:starts[k + 1]]] for k in range(len(self.box))]

    @cached_property
    def _piece_heights(self) -> np.ndarray:
        return self.heights_m[self.parent]

    @cached_property
    def _heights(self) -> list[float]:
        return self.heights_m.tolist()

    def _blocked_pairs(self, out, seg, piece, keep, ax, ay, bx, by) -> np.ndarray:
        """Mark out[seg] for the (segment, piece) pairs whose 2D segment ab meets the piece's
        parent's interior."""
        tol = CONTACT_TOL_M
        bb = self.box[piece]
        sxlo, sxhi = np.minimum(ax, bx), np.maximum(ax, bx)
        sylo, syhi = np.minimum(ay, by), np.maximum(ay, by)
        keep &= (sxhi >= bb[:, 0] - tol) & (sxlo <= bb[:, 2] + tol) \
            & (syhi >= bb[:, 1] - tol) & (sylo <= bb[:, 3] + tol)
        if not keep.any():
            return out
        idx = np.nonzero(keep)[0]
        if len(idx) > _EARLY_OUT_PAIRS_PER_SEGMENT * len(out) and len(idx) > _SMALL_BATCH:
            # Long rays meet many buildings and most are blocked by the first one tested:
            # test each segment's first pair, then the rest only for segments still clear.
            s_idx = seg[idx]
            first = np.ones(len(idx), dtype=bool)
            first[1:] = s_idx[1:] != s_idx[:-1]
            self._narrow(out, seg, piece, bb, ax, ay, bx, by, idx[first])
            rest = idx[~first]
            self._narrow(out, seg, piece, bb, ax, ay, bx, by, rest[~out[seg[rest]]])
        else:
            self._narrow(out, seg, piece, bb, ax, ay, bx, by, idx)
        return out

    def _narrow(self, out, seg, piece, bb, ax, ay, bx, by, idx) -> None:
        if len(idx) == 0:
            return
        seg, piece, bb = seg[idx], piece[idx], bb[idx]
        ax, ay, bx, by = ax[idx], ay[idx], bx[idx], by[idx]
        cross, near = self._crossings(piece, ax, ay, bx, by)
        out[seg[cross]] = True
        # No crossing and no near contact: the segment lies in one face of the piece's
        # boundary, so it is inside the parent exactly when its midpoint is, and it can only
        # be inside if the piece's box holds all of it.
        held = ~cross & ~near & (np.minimum(ax, bx) >= bb[:, 0]) \
            & (np.maximum(ax, bx) <= bb[:, 2]) & (np.minimum(ay, by) >= bb[:, 1]) \
            & (np.maximum(ay, by) <= bb[:, 3])
        held &= ~out[seg]
        if held.any():
            i = np.nonzero(held)[0]
            polys = self._parents[self.parent[piece[i]]]
            inside = shapely.contains_xy(polys, 0.5 * (ax[i] + bx[i]), 0.5 * (ay[i] + by[i]))
            out[seg[i[inside]]] = True
        unsure = near & ~cross & ~out[seg]
        if unsure.any():
            u = np.nonzero(unsure)[0]
            hit = self._exact(self.parent[piece[u]], ax[u], ay[u], bx[u], by[u])
            out[seg[u[hit]]] = True

    @cached_property
    def _parents(self) -> np.ndarray:
        return np.array(self.polygons + (None,), dtype=object)[:-1]

    def _crossings(self, piece, ax, ay, bx, by) -> tuple[np.ndarray, np.ndarray]:
        """Narrow phase for (piece, 2D segment) pairs -> (the segment properly crosses an edge,
        so it enters the interior; some contact is too close for floats: ask GEOS)."""
        tol = CONTACT_TOL_M
        n_pairs = len(piece)
        cross_pair = np.zeros(n_pairs, dtype=bool)
        near_pair = np.zeros(n_pairs, dtype=bool)
        starts = self.edge_start[piece]
        counts = self.edge_start[piece + 1] - starts
        pe, k = _expand(counts)
        e_idx = starts[pe] + k
        if len(e_idx) > _CULL_MIN_ROWS:
            pe, e_idx = self._cull(pe, e_idx, ax, ay, bx, by)
            if len(e_idx) == 0:
                return cross_pair, near_pair
        sdx, sdy = bx - ax, by - ay
        length = np.hypot(sdx, sdy)
        point = length < tol
        safe = np.where(point, 1.0, length)
        pair = np.stack([ax, ay, np.where(point, 1.0, sdx / safe),
                         np.where(point, 0.0, sdy / safe), sdx, sdy])
        x0, y0, edx, edy, einv = np.take(self.edges, e_idx, axis=1)
        pax, pay, pux, puy, psx, psy = np.take(pair, pe, axis=1)
        rx = x0 - pax
        ry = y0 - pay
        # Signed distances of the edge's endpoints from the segment's line ...
        d0 = pux * ry - puy * rx
        d1 = d0 + (pux * edy - puy * edx)
        # ... and of the segment's endpoints from the edge's line.
        da = (edy * rx - edx * ry) * einv
        db = da + (edx * psy - edy * psx) * einv
        cross = (d0 * d1 < 0.0) & (da * db < 0.0)
        near = (np.abs(d0) <= tol) | (np.abs(d1) <= tol) | (np.abs(da) <= tol) \
            | (np.abs(db) <= tol)
        cross_pair[pe[cross]] = True
        near_pair[pe[near]] = True
        return cross_pair, near_pair

    def _cull(self, pe, e_idx, ax, ay, bx, by) -> tuple[np.ndarray, np.ndarray]:
        """Cheap first cut: only edges whose box meets the segment's box can touch it.
        (Row-contiguous (fields, rows) arrays and np.take: about twice as fast as
        fancy-indexing (rows, fields) arrays here.)"""
        tol = CONTACT_TOL_M
        sbox = np.take(np.stack([np.minimum(ax, bx) - tol, np.minimum(ay, by) - tol,
                                 np.maximum(ax, bx) + tol, np.maximum(ay, by) + tol]),
                       pe, axis=1)
        eb = np.take(self.edge_box, e_idx, axis=1)
        hit = eb[0] <= sbox[2]
        hit &= eb[2] >= sbox[0]
        hit &= eb[1] <= sbox[3]
        hit &= eb[3] >= sbox[1]
        rows = np.nonzero(hit)[0]
        return pe[rows], e_idx[rows]

    def _exact(self, parent, ax, ay, bx, by) -> np.ndarray:
        """GEOS decides the near-contact pairs: do the segment's and polygon's interiors meet?"""
        pts = np.stack([np.column_stack([ax, ay]), np.column_stack([bx, by])], axis=1)
        degenerate = (ax == bx) & (ay == by)
        geoms = np.empty(len(ax), dtype=object)
        if (~degenerate).any():
            geoms[~degenerate] = shapely.linestrings(pts[~degenerate])
        if degenerate.any():
            geoms[degenerate] = shapely.points(pts[degenerate, 0])
        return shapely.relate_pattern(self._parents[parent], geoms, _INTERIORS_MEET)

    def points_inside(self, xyz: np.ndarray, *, closed: bool) -> np.ndarray:
        """(N, 3) points -> inside some prism: with `closed` the boundary (walls, roof, ground)
        counts as inside, else only the open interior. A non-finite point is inside nothing."""
        n = len(xyz)
        out = np.zeros(n, dtype=bool)
        if n == 0 or len(self.polygons) == 0:
            return out
        if n <= _SMALL_BATCH:
            return np.array([self._one_inside(*xyz[i].tolist(), closed=closed)
                             for i in range(n)], dtype=bool)
        if n > _CHUNK:
            for i in range(0, n, _CHUNK):
                out[i:i + _CHUNK] = self.points_inside(xyz[i:i + _CHUNK], closed=closed)
            return out
        finite = np.isfinite(xyz).all(axis=1)
        off_grid = np.array([self.grid_x0_m - 1.0, self.grid_y0_m - 1.0, -1.0])
        xyz = np.where(finite[:, None], xyz, off_grid)
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        pt, piece = self._candidates(x, y, x, y)
        if len(pt) == 0:
            return out
        parent = self.parent[piece]
        h = self.heights_m[parent]
        bb = self.box[piece]
        zp, xp, yp = z[pt], x[pt], y[pt]
        if closed:
            ok = (zp >= 0.0) & (zp <= h)
        else:
            ok = (zp > 0.0) & (zp < h)
        tol = CONTACT_TOL_M
        ok &= (xp >= bb[:, 0] - tol) & (xp <= bb[:, 2] + tol) \
            & (yp >= bb[:, 1] - tol) & (yp <= bb[:, 3] + tol)
        if not ok.any():
            return out
        i = np.nonzero(ok)[0]
        test = shapely.intersects_xy if closed else shapely.contains_xy
        hit = test(self._parents[parent[i]], xp[i], yp[i])
        out[pt[i[hit]]] = True
        return out

    def _one_inside(self, x: float, y: float, z: float, *, closed: bool) -> bool:
        """One point, plain Python: the simulator asks for its few UAVs every step."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return False
        tol = CONTACT_TOL_M
        ix = math.floor((x - self.grid_x0_m) / self.cell_m)
        iy = math.floor((y - self.grid_y0_m) / self.cell_m)
        if not (0 <= ix < self.nx and 0 <= iy < self.ny):
            # The grid covers every piece's box, but a point within tol of the grid's edge
            # may still sit on a piece's boundary.
            ix = min(max(ix, 0), self.nx - 1)
            iy = min(max(iy, 0), self.ny - 1)
        cell = iy * self.nx + ix
        test = shapely.intersects_xy if closed else shapely.contains_xy
        for k in self.cell_items[self.cell_start[cell]:self.cell_start[cell + 1]].tolist():
            parent = int(self.parent[k])
            h = self._heights[parent]
            if not ((0.0 <= z <= h) if closed else (0.0 < z < h)):
                continue
            b = self.box[k]
            if b[0] - tol <= x <= b[2] + tol and b[1] - tol <= y <= b[3] + tol \
                    and test(self.polygons[parent], x, y):
                return True
        return False

    def point_in_interior(self, x: float, y: float) -> bool:
        """One 2D point strictly inside some polygon: a low-overhead scalar path."""
        if not self.polygons:
            return False
        ix = math.floor((x - self.grid_x0_m) / self.cell_m)
        iy = math.floor((y - self.grid_y0_m) / self.cell_m)
        if not (0 <= ix < self.nx and 0 <= iy < self.ny):
            return False
        cell = iy * self.nx + ix
        for k in self.cell_items[self.cell_start[cell]:self.cell_start[cell + 1]].tolist():
            b = self.box[k]
            if b[0] <= x <= b[2] and b[1] <= y <= b[3] \
                    and shapely.contains_xy(self.polygons[self.parent[k]], x, y):
                return True
        return False
