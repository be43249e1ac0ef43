//! Which road tiles a car part touches (spec §5.1): Box2D's sensor overlap reproduced with a
//! separating-axis test that counts polygons closer than the two 0.01 skins as touching, and a
//! coarse uniform grid so each query only tests the few tiles near the part.

/// Polygons this close already touch (two Box2D polygon skins of 0.01).
pub(crate) const CONTACT_SKIN: f64 = 0.02;
/// Side of a grid cell; a tile (3.5 × 13.3) spans only a few cells, a wheel at most four.
const CELL: f64 = 8.0;

/// A convex polygon of at most 8 vertices, counter-clockwise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Convex {
    points: [[f64; 2]; 8],
    len: usize,
}

impl Convex {
    /// The convex hull of `points` (Box2D senses a tile quad through its hull, which matters
    /// when a sharp turn folds the inner edge of a quad over itself).
    pub(crate) fn hull(points: &[[f64; 2]]) -> Convex {
        let mut sorted: Vec<[f64; 2]> = points.to_vec();
        sorted.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
        sorted.dedup();
        let mut hull: Vec<[f64; 2]> = Vec::with_capacity(sorted.len() * 2);
        // Andrew's monotone chain: lower chain left to right, then upper chain back.
        for pass in 0..2 {
            let start = hull.len();
            let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
                Box::new(sorted.iter())
            } else {
                Box::new(sorted.iter().rev())
            };
            for &p in iter {
                while hull.len() >= start + 2
                    && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
                {
                    hull.pop();
                }
                hull.push(p);
            }
            hull.pop();
        }
        let mut out = Convex {
            points: [[0.0; 2]; 8],
            len: hull.len().min(8),
        };
        out.points[..out.len].copy_from_slice(&hull[..out.len]);
        out
    }

    /// The polygon with every vertex mapped by `f` (a rigid motion keeps it convex and CCW).
    pub(crate) fn map(&self, f: impl Fn([f64; 2]) -> [f64; 2]) -> Convex {
        let mut out = *self;
        for p in &mut out.points[..self.len] {
            *p = f(*p);
        }
        out
    }

    /// The vertices, counter-clockwise.
    pub(crate) fn points(&self) -> &[[f64; 2]] {
        &self.points[..self.len]
    }

    /// Axis-aligned bounds: [min_x, min_y, max_x, max_y].
    pub(crate) fn bounds(&self) -> [f64; 4] {
        bounds_of(self.points())
    }
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Most vertices a polygon's axes are kept for ([`Convex`]'s limit).
const MAX_AXES: usize = 8;

/// Each edge's outward normal (of a CCW polygon) and its length, the separating axes of the
/// polygon. Kept per tile and computed once per query part, so a candidate pair costs
/// dot products only; the values are those the test would compute on the spot.
#[derive(Clone, Copy, Debug, PartialEq)]
struct EdgeAxes {
    normals: [[f64; 3]; MAX_AXES],
    len: usize,
}

impl EdgeAxes {
    /// The axes of `points` (at most [`MAX_AXES`] of them are used).
    fn of(points: &[[f64; 2]]) -> EdgeAxes {
        let mut axes = EdgeAxes {
            normals: [[0.0; 3]; MAX_AXES],
            len: points.len().min(MAX_AXES),
        };
        for (i, normal) in axes.normals[..axes.len].iter_mut().enumerate() {
            *normal = edge_normal(points[i], points[(i + 1) % points.len()]);
        }
        axes
    }

    /// True when some edge of `a` (whose axes these are) separates `a` from `b` by at least
    /// `margin`.
    fn separate(&self, a: &[[f64; 2]], b: &[[f64; 2]], margin: f64) -> bool {
        self.normals[..self.len]
            .iter()
            .zip(a)
            .any(|(&normal, &p)| separated_along(p, normal, b, margin))
    }
}

/// Outward normal of the CCW edge p→q, unnormalised, with its length.
fn edge_normal(p: [f64; 2], q: [f64; 2]) -> [f64; 3] {
    let (nx, ny) = (q[1] - p[1], p[0] - q[0]);
    [nx, ny, nx.hypot(ny)]
}

/// Whether every vertex of `b` lies at least `margin` beyond the edge through `p` with
/// outward normal `[nx, ny, len]` (gaps normalised so they are distances). Stops at the
/// first vertex within the margin: the smallest gap is ≥ `margin` exactly when every gap is.
fn separated_along(p: [f64; 2], [nx, ny, len]: [f64; 3], b: &[[f64; 2]], margin: f64) -> bool {
    len != 0.0
        && b.iter()
            .all(|v| ((v[0] - p[0]) * nx + (v[1] - p[1]) * ny) / len >= margin)
}

/// True when some edge normal of `a` separates `a` from `b` by at least `margin`.
fn separated_by_edges_of(a: &[[f64; 2]], b: &[[f64; 2]], margin: f64) -> bool {
    (0..a.len()).any(|i| separated_along(a[i], edge_normal(a[i], a[(i + 1) % a.len()]), b, margin))
}

/// Whether two convex polygons (CCW) are within `margin` of each other, by the separating-axis
/// theorem. Near two corners it is slightly generous (the margin is square, not round), which
/// is well below anything the reward or friction can notice.
pub(crate) fn overlaps(a: &[[f64; 2]], b: &[[f64; 2]], margin: f64) -> bool {
    !separated_by_edges_of(a, b, margin) && !separated_by_edges_of(b, a, margin)
}

/// The bounds of nothing: the identity of [`union`].
const NO_BOUNDS: [f64; 4] = [
    f64::INFINITY,
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::NEG_INFINITY,
];

/// The smallest box holding boxes `a` and `b` ([min_x, min_y, max_x, max_y]).
fn union(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[2].max(b[2]),
        a[3].max(b[3]),
    ]
}

/// Axis-aligned bounds of `points`: [min_x, min_y, max_x, max_y] (those of their hull).
pub(crate) fn bounds_of(points: &[[f64; 2]]) -> [f64; 4] {
    points
        .iter()
        .fold(NO_BOUNDS, |b, &[x, y]| union(b, [x, y, x, y]))
}

fn bounds_touch(a: &[f64; 4], b: &[f64; 4], margin: f64) -> bool {
    a[0] - margin <= b[2] && b[0] - margin <= a[2] && a[1] - margin <= b[3] && b[1] - margin <= a[3]
}

/// The tiles of one track, ready for overlap queries.
#[derive(Clone, Debug)]
pub(crate) struct TileField {
    hulls: Vec<Convex>,
    axes: Vec<EdgeAxes>,
    bounds: Vec<[f64; 4]>,
    origin: [f64; 2],
    cols: usize,
    rows: usize,
    /// Cell c's tiles are `items[starts[c]..starts[c + 1]]` (compressed rows).
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl TileField {
    /// Indexes the tile quads (track order).
    pub(crate) fn new<'a>(quads: impl IntoIterator<Item = &'a [[f64; 2]; 4]>) -> TileField {
        let hulls: Vec<Convex> = quads.into_iter().map(|q| Convex::hull(q)).collect();
        let bounds: Vec<[f64; 4]> = hulls.iter().map(Convex::bounds).collect();
        let axes = hulls.iter().map(|h| EdgeAxes::of(h.points())).collect();
        let all = bounds.iter().fold(NO_BOUNDS, |a, &b| union(a, b));
        let origin = if bounds.is_empty() {
            [0.0; 2]
        } else {
            [all[0], all[1]]
        };
        let span = |lo: f64, hi: f64| {
            if hi > lo {
                ((hi - lo) / CELL) as usize + 1
            } else {
                1
            }
        };
        let (cols, rows) = (span(all[0], all[2]), span(all[1], all[3]));
        let mut field = TileField {
            hulls,
            axes,
            bounds,
            origin,
            cols,
            rows,
            starts: vec![0; cols * rows + 1],
            items: Vec::new(),
        };
        field.fill_cells();
        field
    }

    /// Inclusive cell ranges an AABB covers, clipped to the grid; `None` when outside it.
    fn cell_range(&self, b: &[f64; 4]) -> Option<([usize; 2], [usize; 2])> {
        let to_cell = |v: f64, o: f64| ((v - o) / CELL).floor();
        let (x0, x1) = (
            to_cell(b[0] - CONTACT_SKIN, self.origin[0]),
            to_cell(b[2] + CONTACT_SKIN, self.origin[0]),
        );
        let (y0, y1) = (
            to_cell(b[1] - CONTACT_SKIN, self.origin[1]),
            to_cell(b[3] + CONTACT_SKIN, self.origin[1]),
        );
        let (cols, rows) = (self.cols as f64, self.rows as f64);
        if x1 < 0.0 || y1 < 0.0 || x0 >= cols || y0 >= rows || x0.is_nan() || y0.is_nan() {
            return None;
        }
        let clip = |v: f64, n: f64| v.clamp(0.0, n - 1.0) as usize;
        Some((
            [clip(x0, cols), clip(x1, cols)],
            [clip(y0, rows), clip(y1, rows)],
        ))
    }

    fn fill_cells(&mut self) {
        let ranges: Vec<_> = self.bounds.iter().map(|b| self.cell_range(b)).collect();
        let mut counts = vec![0u32; self.cols * self.rows];
        let cells = |r: &([usize; 2], [usize; 2]), cols: usize| {
            let (xs, ys) = *r;
            (ys[0]..=ys[1]).flat_map(move |y| (xs[0]..=xs[1]).map(move |x| y * cols + x))
        };
        for r in ranges.iter().flatten() {
            for c in cells(r, self.cols) {
                counts[c] += 1;
            }
        }
        for (c, n) in counts.iter().enumerate() {
            self.starts[c + 1] = self.starts[c] + n;
        }
        let mut next: Vec<u32> = self.starts[..counts.len()].to_vec();
        self.items = vec![0; *self.starts.last().unwrap_or(&0) as usize];
        for (tile, r) in ranges.iter().enumerate() {
            if let Some(r) = r {
                for c in cells(r, self.cols) {
                    self.items[next[c] as usize] = tile as u32;
                    next[c] += 1;
                }
            }
        }
    }

    /// Appends to `out`, in increasing order and without repeats, every tile the convex
    /// polygon `part` touches.
    pub(crate) fn touching(&self, part: &[[f64; 2]], out: &mut Vec<u32>) {
        let start = out.len();
        let b = bounds_of(part);
        let Some((xs, ys)) = self.cell_range(&b) else {
            return;
        };
        let part_axes = (part.len() <= MAX_AXES).then(|| EdgeAxes::of(part));
        let meets = |t: usize| {
            let tile = self.hulls[t].points();
            match &part_axes {
                Some(axes) => {
                    !axes.separate(part, tile, CONTACT_SKIN)
                        && !self.axes[t].separate(tile, part, CONTACT_SKIN)
                }
                None => overlaps(part, tile, CONTACT_SKIN),
            }
        };
        for y in ys[0]..=ys[1] {
            for x in xs[0]..=xs[1] {
                let c = y * self.cols + x;
                let cell = &self.items[self.starts[c] as usize..self.starts[c + 1] as usize];
                for &tile in cell {
                    let t = tile as usize;
                    if bounds_touch(&self.bounds[t], &b, CONTACT_SKIN) && meets(t) {
                        out.push(tile);
                    }
                }
            }
        }
        out[start..].sort_unstable();
        let mut unique = start;
        for i in start..out.len() {
            if i == start || out[i] != out[unique - 1] {
                out[unique] = out[i];
                unique += 1;
            }
        }
        out.truncate(unique);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SQUARE: [[f64; 2]; 4] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];

    fn shifted(dx: f64, dy: f64) -> [[f64; 2]; 4] {
        SQUARE.map(|[x, y]| [x + dx, y + dy])
    }

    #[test]
    fn skin_counts_near_polygons_as_touching() {
        assert!(overlaps(&SQUARE, &shifted(1.015, 0.0), CONTACT_SKIN));
        assert!(!overlaps(&SQUARE, &shifted(1.025, 0.0), CONTACT_SKIN));
        assert!(overlaps(&SQUARE, &shifted(0.5, 0.5), CONTACT_SKIN));
    }

    #[test]
    fn rotated_polygons_are_separated_by_their_own_axes() {
        // A diamond whose corner points at the square's corner from 0.1 away diagonally.
        let d = 0.1 / 2f64.sqrt() + 1.0;
        let diamond = [[d, d], [d + 0.5, d - 0.5], [d + 1.0, d], [d + 0.5, d + 0.5]];
        let diamond = Convex::hull(&diamond);
        assert!(!overlaps(&SQUARE, diamond.points(), CONTACT_SKIN));
    }

    #[test]
    fn hull_of_a_folded_quad_is_convex_and_ccw() {
        let bowtie = [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]];
        let hull = Convex::hull(&bowtie);
        assert_eq!(hull.points(), &SQUARE);
    }

    #[test]
    fn grid_query_finds_exactly_the_brute_force_set() {
        let quads: Vec<[[f64; 2]; 4]> = (0..60)
            .map(|i| shifted(i as f64 * 3.5 - 100.0, (i as f64 * 0.3).sin() * 20.0))
            .collect();
        let field = TileField::new(&quads);
        let probe = |x: f64, y: f64| [[x, y], [x + 0.56, y], [x + 0.56, y + 1.08], [x, y + 1.08]];
        for k in 0..400 {
            let (x, y) = (k as f64 * 0.55 - 105.0, ((k as f64) * 0.07).sin() * 21.0);
            let part = probe(x, y);
            let mut got = Vec::new();
            field.touching(&part, &mut got);
            let want: Vec<u32> = (0..quads.len() as u32)
                .filter(|&t| {
                    overlaps(
                        &part,
                        Convex::hull(&quads[t as usize]).points(),
                        CONTACT_SKIN,
                    )
                })
                .collect();
            assert_eq!(got, want, "probe {k}");
        }
    }

    #[test]
    fn far_away_parts_touch_nothing() {
        let field = TileField::new(&[SQUARE]);
        let mut out = Vec::new();
        field.touching(&shifted(500.0, -500.0), &mut out);
        assert!(out.is_empty());
    }
}
