//! Coverage: flat pixels and 8-sample edge pixels. A polygon's rows become spans; a pixel it
//! covers whole takes its palette index, a pixel an edge crosses keeps per-sample indices, and
//! the resolve pass turns both into RGB.

#[cfg(target_arch = "x86_64")]
use super::avx2;
use super::geometry::MAX_VERTICES;
use super::palette::{EDGE, Palette, bias};

/// Samples per pixel, one per sub-row.
pub(super) const SAMPLES: usize = 8;

/// The palette indices of a pixel's samples, one byte each.
pub(super) type Samples = u64;
/// One bit per sample of a pixel.
pub(super) type Mask = u8;

/// Horizontal sample offset of sub-row `s`: the rank-1 lattice (s, 3s mod 8), an n-rooks
/// pattern that resolves near-horizontal and near-vertical edges (most of ours) in 9 levels.
/// Eight samples instead of sixteen halve the per-row work; docs/FRAMES.md has what that
/// costs in agreement with the reference.
pub(super) const SAMPLE_X: [f64; SAMPLES] = {
    let mut x = [0.0; SAMPLES];
    let mut s = 0;
    while s < SAMPLES {
        x[s] = ((3 * s) % SAMPLES) as f64 / SAMPLES as f64 + 0.5 / SAMPLES as f64;
        s += 1;
    }
    x
};

/// Byte masks for a sample mask: bit n set → byte n is 0xFF.
pub(super) const BYTE_MASK: [Samples; 256] = {
    let mut t = [0; 256];
    let mut m = 0;
    while m < 256 {
        let mut n = 0;
        while n < 8 {
            if m & (1 << n) != 0 {
                t[m] |= 0xFF << (8 * n);
            }
            n += 1;
        }
        m += 1;
    }
    t
};

pub(super) fn splat(idx: u8) -> Samples {
    Samples::from(idx) * (Samples::MAX / 255)
}

pub(super) fn expand(mask: Mask) -> Samples {
    BYTE_MASK[usize::from(mask)]
}

/// Per-pixel coverage state of one frame.
#[derive(Clone, Debug)]
pub(super) struct Coverage {
    pub(super) width: usize,
    pub(super) height: usize,
    /// Palette index of a pixel one colour covers completely, or [`EDGE`].
    pub(super) flat: Vec<u8>,
    /// The sample indices (one byte each) of [`EDGE`] pixels; stale elsewhere.
    pub(super) samples: Vec<Samples>,
    /// Every pixel that became [`EDGE`] this frame (some may be flat again since).
    pub(super) edge_pixels: Vec<usize>,
}

/// Horizontal sample offsets as f32, the precision the per-row work runs in (a sixteenth
/// of a pixel is exact in f32 for frames up to 2^19 pixels wide).
pub(super) const SAMPLE_X32: [f32; SAMPLES] = {
    let mut x = [0.0; SAMPLES];
    let mut s = 0;
    while s < SAMPLES {
        x[s] = SAMPLE_X[s] as f32;
        s += 1;
    }
    x
};

/// The nearest and farthest sample offsets from a pixel's left edge.
pub(super) const SAMPLE_X_MIN: f32 = 0.5 / SAMPLES as f32;
pub(super) const SAMPLE_X_MAX: f32 = 1.0 - SAMPLE_X_MIN;

/// Which of pixel `c`'s samples lie inside the sub-row spans `[left[s], right[s]]`.
#[inline(always)]
pub(super) fn sample_mask(left: [f32; SAMPLES], right: [f32; SAMPLES], c: i32) -> Mask {
    let base = c as f32;
    let inside: [bool; SAMPLES] = std::array::from_fn(|s| {
        let x = base + SAMPLE_X32[s];
        (left[s] <= x) & (x <= right[s])
    });
    inside
        .iter()
        .enumerate()
        .fold(0, |mask, (s, &inside)| mask | (Mask::from(inside) << s))
}

/// `op` folded over the lanes pairwise (halves, then quarters), which vectorises where a
/// running fold would not: min and max give the same result in any order.
#[inline(always)]
pub(super) fn reduce(lanes: [f32; SAMPLES], op: fn(f32, f32) -> f32) -> f32 {
    let quad: [f32; 4] = std::array::from_fn(|i| op(lanes[i], lanes[i + 4]));
    let pair: [f32; 2] = std::array::from_fn(|i| op(quad[i], quad[i + 2]));
    op(pair[0], pair[1])
}

/// One polygon edge as the per-row sampler reads it. Sample lines are counted in sub-rows:
/// sub-row k's line is at y = (k + ½)/[`SAMPLES`], and the edge owns the lines with
/// `top ≤ k + ½ < bottom` (its y extent scaled by [`SAMPLES`]), so a vertex on a line is
/// counted once.
#[derive(Clone, Copy, Debug)]
pub(super) struct Edge {
    pub(super) top: f64,
    pub(super) bottom: f64,
    /// The edge's line: x = x0 + (y − y0)·slope.
    pub(super) x0: f64,
    pub(super) y0: f64,
    pub(super) slope: f64,
}

impl Edge {
    /// Edge p→q, or `None` when it is horizontal (it owns no sample line).
    fn between(p: [f64; 2], q: [f64; 2]) -> Option<Edge> {
        let (top, bottom) = if p[1] <= q[1] { (p, q) } else { (q, p) };
        (top[1] != bottom[1]).then(|| Edge {
            top: top[1] * SAMPLES as f64,
            bottom: bottom[1] * SAMPLES as f64,
            x0: top[0],
            y0: top[1],
            slope: (bottom[0] - top[0]) / (bottom[1] - top[1]),
        })
    }
}

/// A run of sub-rows above or below a grown polygon that takes the x range of its top or
/// bottom vertices (in sub-row units as [`Edge`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct Cap {
    pub(super) top: f64,
    pub(super) bottom: f64,
    pub(super) x: [f64; 2],
}

/// Lane values of one pixel row's sub-row lines: k + ½ for its [`SAMPLES`] sub-rows k.
#[inline(always)]
pub(super) fn sub_row_lines(r: usize) -> [f64; SAMPLES] {
    // One integer conversion and exact additions (small integers plus ½ are exact in f64).
    let first = (r * SAMPLES) as f64;
    std::array::from_fn(|s| first + (s as f64 + 0.5))
}

/// Whether any of the lines in `lines` (ascending) falls in [top, bottom).
#[inline(always)]
pub(super) fn meets_lines(lines: &[f64; SAMPLES], top: f64, bottom: f64) -> bool {
    top <= lines[SAMPLES - 1] && lines[0] < bottom
}

/// One pixel row's sub-row spans, grown, and the columns they reach.
#[derive(Clone, Copy, Debug)]
pub(super) struct RowSpans {
    pub(super) left: [f32; SAMPLES],
    pub(super) right: [f32; SAMPLES],
    /// The first and last column that can hold an inside sample, and the first and last
    /// whose samples all are inside, clamped to the frame (`[0, w]`, `[−1, w − 1]`).
    pub(super) columns: [i32; 4],
}

/// [`RowSpans::columns`] from the span extremes, for a frame `width` pixels wide.
#[inline(always)]
pub(super) fn span_columns(
    [left_min, left_max]: [f32; 2],
    [right_min, right_max]: [f32; 2],
    width: i32,
) -> [i32; 4] {
    [
        ceil_i32(f64::from(left_min - SAMPLE_X_MAX), 0, width),
        floor_i32(f64::from(right_max - SAMPLE_X_MIN), -1, width - 1),
        ceil_i32(f64::from(left_max - SAMPLE_X_MIN), 0, width),
        floor_i32(f64::from(right_min - SAMPLE_X_MAX), -1, width - 1),
    ]
}

/// The leftmost and rightmost crossing of each of row `r`'s sub-row lines with `edges` and
/// `caps` (±∞ where nothing crosses), widened by `grow` on each side. Every lane is
/// computed and the unowned ones masked out, so the loops run as straight vector code, a
/// row at a time; edges and caps that own none of the row's lines are skipped. The lanes
/// stay f64 until the end: rounding to f32 is monotonic, so the extremes round to the same
/// values as the rounded crossings would, and one lane type keeps the loops in whole vectors.
#[inline(always)]
pub(super) fn row_spans(r: usize, edges: &[Edge], caps: &[Cap], band: &RowBand) -> RowSpans {
    let lines = sub_row_lines(r);
    let mut left = [f64::INFINITY; SAMPLES];
    let mut right = [f64::NEG_INFINITY; SAMPLES];
    // Selects and non-short-circuit `&` keep the lane loops free of branches.
    let mut cross = |top: f64, bottom: f64, x: [f64; SAMPLES], x_right: [f64; SAMPLES]| {
        for s in 0..SAMPLES {
            let owned = (top <= lines[s]) & (lines[s] < bottom);
            left[s] = lesser(left[s], if owned { x[s] } else { f64::INFINITY });
            right[s] = greater(right[s], if owned { x_right[s] } else { f64::NEG_INFINITY });
        }
    };
    for e in edges
        .iter()
        .filter(|e| meets_lines(&lines, e.top, e.bottom))
    {
        let x = std::array::from_fn(|s| e.x0 + (lines[s] / SAMPLES as f64 - e.y0) * e.slope);
        cross(e.top, e.bottom, x, x);
    }
    for c in caps.iter().filter(|c| meets_lines(&lines, c.top, c.bottom)) {
        cross(c.top, c.bottom, [c.x[0]; SAMPLES], [c.x[1]; SAMPLES]);
    }
    let left = left.map(|x| x as f32 - band.grow);
    let right = right.map(|x| x as f32 + band.grow);
    let columns = span_columns(
        [reduce(left, lesser), reduce(left, greater)],
        [reduce(right, lesser), reduce(right, greater)],
        band.width,
    );
    RowSpans {
        left,
        right,
        columns,
    }
}

/// Which kernels a fill or resolve runs: the fastest this CPU has, or the portable ones.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Kernels {
    Fastest,
    #[cfg_attr(not(test), allow(dead_code))]
    Portable,
}

/// `run.fill(idx)` for the flat run of one polygon row. Runs of up to 96 bytes (any run of
/// the observation) are written with a few fixed-size, possibly overlapping stores that
/// compile inline (no `memset` call, which in the AVX2 frame also costs a `vzeroupper` and
/// register spills around it); longer runs (video frames) call `fill`.
#[inline(always)]
pub(super) fn fill_run(run: &mut [u8], idx: u8) {
    let n = run.len();
    let v = [idx; 32];
    match n {
        97.. => run.fill(idx),
        32.. => {
            run[..32].copy_from_slice(&v);
            if n > 64 {
                run[32..64].copy_from_slice(&v);
            }
            run[n - 32..].copy_from_slice(&v);
        }
        16.. => {
            run[..16].copy_from_slice(&v[..16]);
            run[n - 16..].copy_from_slice(&v[..16]);
        }
        8.. => {
            run[..8].copy_from_slice(&v[..8]);
            run[n - 8..].copy_from_slice(&v[..8]);
        }
        4.. => {
            run[..4].copy_from_slice(&v[..4]);
            run[n - 4..].copy_from_slice(&v[..4]);
        }
        // A loop here would become a `memset` call again.
        3 => run.copy_from_slice(&v[..3]),
        2 => run.copy_from_slice(&v[..2]),
        1 => run[0] = idx,
        _ => {}
    }
}

/// The pixel rows one polygon covers, its palette index and its horizontal growth, and
/// the frame width.
pub(super) struct RowBand {
    pub(super) rows: std::ops::Range<usize>,
    pub(super) idx: u8,
    pub(super) grow: f32,
    pub(super) width: i32,
}

impl Coverage {
    pub(super) fn new(width: usize, height: usize) -> Coverage {
        Coverage {
            width,
            height,
            flat: vec![0; width * height],
            samples: vec![0; width * height],
            edge_pixels: Vec::new(),
        }
    }

    pub(super) fn clear(&mut self, idx: u8) {
        self.flat.fill(idx);
        self.edge_pixels.clear();
    }

    /// Fills a convex polygon (output pixel coordinates, either winding) with palette index
    /// `idx`, touching only `rows`. `grow` widens it by that many output pixels on each side
    /// (x) and above and below (y), the way a scanline fill that includes its boundary
    /// pixels does: every row's span is widened horizontally, and the extreme rows take the
    /// span of the top or bottom vertices. Points past the first [`MAX_VERTICES`] are ignored.
    pub(super) fn fill_convex(
        &mut self,
        points: &[[f64; 2]],
        idx: u8,
        rows: std::ops::Range<usize>,
        grow: [f64; 2],
    ) {
        self.fill_convex_with(points, idx, rows, grow, Kernels::Fastest);
    }

    /// [`Self::fill_convex`] with a choice of row kernels (the tests compare them).
    pub(super) fn fill_convex_with(
        &mut self,
        points: &[[f64; 2]],
        idx: u8,
        rows: std::ops::Range<usize>,
        grow: [f64; 2],
        kernels: Kernels,
    ) {
        // Our polygons have at most MAX_VERTICES corners; the edges live on the stack.
        let points = &points[..points.len().min(MAX_VERTICES)];
        let Some(bounds) = Bounds::of(points) else {
            return;
        };
        let Some((r0, r1)) = self.visible_rows(&bounds, grow, rows) else {
            return;
        };
        // Only a polygon whose box spans every column can contain a whole band of rows;
        // the box test spares the ~20 cross products for all the others.
        let spans_width = bounds.x[0] <= 0.0 && bounds.x[1] >= self.width as f64;
        if spans_width && covers_rect(points, [self.width as f64, r0 as f64, r1 as f64]) {
            self.flat[r0 * self.width..r1 * self.width].fill(idx);
            return;
        }
        // Left uninitialised: zeroing the array costs a `memset` call per polygon.
        let mut slots = [std::mem::MaybeUninit::<Edge>::uninit(); MAX_VERTICES];
        let mut count = 0;
        for (i, &p) in points.iter().enumerate() {
            let q = points[(i + 1) % points.len()];
            if let Some(edge) = Edge::between(p, q) {
                slots[count].write(edge);
                count += 1;
            }
        }
        // SAFETY: the first `count` slots were written just above.
        let edges = unsafe { std::slice::from_raw_parts(slots.as_ptr().cast::<Edge>(), count) };
        let caps = bounds.caps(grow[1]);
        let caps = if grow[1] > 0.0 { &caps[..] } else { &[] };
        let gx = grow[0].max(0.0) as f32;
        let band = RowBand {
            rows: r0..r1,
            idx,
            grow: gx,
            width: self.width as i32,
        };
        self.cover_band(&band, edges, caps, kernels);
    }

    /// Covers the rows of `band` with the fastest row kernels that `kernels` allows here.
    fn cover_band(&mut self, band: &RowBand, edges: &[Edge], caps: &[Cap], kernels: Kernels) {
        #[cfg(target_arch = "x86_64")]
        if kernels == Kernels::Fastest && crate::simd::has_avx2() {
            // SAFETY: the CPU has AVX2, all `cover_rows_avx2` needs.
            return unsafe { self.cover_rows_avx2(band, edges, caps) };
        }
        self.cover_rows(band, edges, caps, row_spans, sample_mask);
    }

    /// Covers the rows of `band` with the polygon of `edges` and `caps`, `spans` and `mask`
    /// being the lane kernels ([`row_spans`] and [`sample_mask`] or their AVX2 forms,
    /// which give the same bits).
    #[inline(always)]
    fn cover_rows(
        &mut self,
        band: &RowBand,
        edges: &[Edge],
        caps: &[Cap],
        spans: impl Fn(usize, &[Edge], &[Cap], &RowBand) -> RowSpans,
        mask: impl Fn([f32; SAMPLES], [f32; SAMPLES], i32) -> Mask,
    ) {
        for r in band.rows.clone() {
            self.cover_row(r, spans(r, edges, caps, band), band.idx, &mask);
        }
    }

    /// [`Self::cover_rows`] with the AVX2 kernels, compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn cover_rows_avx2(&mut self, band: &RowBand, edges: &[Edge], caps: &[Cap]) {
        // Closures inherit the enclosing function's target features, so these calls are safe.
        self.cover_rows(
            band,
            edges,
            caps,
            |r, edges, caps, band| avx2::row_spans(r, edges, caps, band),
            |left, right, c| avx2::sample_mask(left, right, c),
        );
    }

    /// The pixel rows the (grown) polygon's bounding box meets within `rows`, or `None` when
    /// it is off the frame.
    fn visible_rows(
        &self,
        bounds: &Bounds,
        [gx, gy]: [f64; 2],
        rows: std::ops::Range<usize>,
    ) -> Option<(usize, usize)> {
        let ([xmin, xmax], [ymin, ymax]) = (bounds.x, bounds.y);
        let (ymin, ymax) = (ymin - gy, ymax + gy);
        let end = rows.end.min(self.height);
        if xmax + gx < 0.0 || xmin - gx >= self.width as f64 || ymax < rows.start as f64 {
            return None;
        }
        let r0 = floor_within(ymin, rows.start, end);
        let r1 = ceil_within(ymax, 0, end);
        (r0 < r1).then_some((r0, r1))
    }

    /// Applies one polygon to row `r`, given its sub-row spans: flat colour on the pixels
    /// every span covers whole, sample updates on the pixels a span ends in.
    #[inline(always)]
    fn cover_row(
        &mut self,
        r: usize,
        spans: RowSpans,
        idx: u8,
        mask: impl Fn([f32; SAMPLES], [f32; SAMPLES], i32) -> Mask,
    ) {
        let RowSpans {
            left,
            right,
            columns: [lo, hi, full_lo, full_hi],
        } = spans;
        let row = r * self.width;
        // The pixels a span ends in: one run when no pixel is covered whole, else the two
        // on either side of the flat run. One loop over both keeps it a single inlined body;
        // half-open ranges in an array, not a `Chain` of inclusive ones, keep its step cheap.
        let (left_end, right_start) = if full_lo > full_hi {
            (hi + 1, hi + 1)
        } else {
            fill_run(
                &mut self.flat[row + full_lo as usize..=row + full_hi as usize],
                idx,
            );
            (full_lo, full_hi + 1)
        };
        for ends in [lo..left_end, right_start..hi + 1] {
            for c in ends {
                self.cover_pixel(row + c as usize, mask(left, right, c), idx);
            }
        }
    }

    /// Overwrites the samples in `mask` of pixel `i` with `idx`.
    #[inline(always)]
    fn cover_pixel(&mut self, i: usize, mask: Mask, idx: u8) {
        match mask {
            0 => {}
            Mask::MAX => self.flat[i] = idx,
            _ => {
                let old = match self.flat[i] {
                    EDGE => self.samples[i],
                    flat => {
                        self.edge_pixels.push(i);
                        splat(flat)
                    }
                };
                let keep = expand(mask);
                self.samples[i] = (old & !keep) | (splat(idx) & keep);
                self.flat[i] = EDGE;
            }
        }
    }

    /// Writes the frame: flat pixels from the biased palette, then edge pixels as the
    /// rounded mean of their samples, biased the same way. The flat pass is branch-free:
    /// an edge pixel gets a stand-in that the second pass overwrites.
    pub(super) fn resolve(&self, palette: &Palette, out: &mut [u8]) {
        self.resolve_with(palette, out, Kernels::Fastest);
    }

    /// [`Self::resolve`] with a choice of kernels (the tests compare them): with AVX2 and a
    /// palette its tables hold, the vector passes (the few pixels past the last whole group
    /// of 16 by the portable flat pass), else the portable passes.
    pub(super) fn resolve_with(&self, palette: &Palette, out: &mut [u8], kernels: Kernels) {
        let n = self.flat.len().min(out.len() / 3);
        let (out, flat) = (&mut out[..3 * n], &self.flat[..n]);
        let edges = self.edge_pixels.iter().copied();
        let edges = edges.filter(|&i| i < n && flat[i] == EDGE);
        #[cfg(target_arch = "x86_64")]
        if kernels == Kernels::Fastest && vector_palette(palette) {
            // SAFETY: `vector_palette` found AVX2, all the two kernels need.
            let done = unsafe { avx2::flat_colours(palette, flat, out) };
            flat_colours(palette, &flat[done..], &mut out[3 * done..]);
            // SAFETY: as above.
            return unsafe { avx2::edge_colours(palette, &self.samples, edges, out) };
        }
        flat_colours(palette, flat, out);
        for i in edges {
            out[3 * i..3 * i + 3].copy_from_slice(&mean_colour(palette, self.samples[i])[..3]);
        }
    }
}

/// Whether the AVX2 resolve kernels can serve `palette` on this CPU (their lookup tables
/// hold [`avx2::FLAT_COLOURS`] colours).
#[cfg(target_arch = "x86_64")]
pub(super) fn vector_palette(palette: &Palette) -> bool {
    palette.len <= avx2::FLAT_COLOURS && crate::simd::has_avx2()
}

/// The biased colour of each index in `flat`, written to `out` (3 bytes a pixel), four
/// pixels as an 8-byte and a 4-byte store.
pub(super) fn flat_colours(palette: &Palette, flat: &[u8], out: &mut [u8]) {
    let mut pixels = out.chunks_exact_mut(12);
    let mut indices = flat.chunks_exact(4);
    let colour = |idx: u8| u64::from(u32::from_le_bytes(palette.biased[usize::from(idx)]));
    for (dst, quad) in (&mut pixels).zip(&mut indices) {
        let [a, b, c, d] = [quad[0], quad[1], quad[2], quad[3]].map(colour);
        let (low, high) = (a | b << 24 | c << 48, c >> 16 | d << 8);
        dst[..8].copy_from_slice(&low.to_le_bytes());
        dst[8..].copy_from_slice(&(high as u32).to_le_bytes());
    }
    for (dst, &idx) in pixels
        .into_remainder()
        .chunks_exact_mut(3)
        .zip(indices.remainder())
    {
        dst.copy_from_slice(&palette.biased[usize::from(idx)][..3]);
    }
}

// Span ends come from finite vertices (`Bounds::of` drops the rest) and ±∞ sentinels, never
// NaN, so a plain compare does; `f32::min`'s NaN handling costs several instructions in
// the per-sub-row loops, where a compare-and-select is one `minss`.

/// The smaller of two non-NaN values.
#[inline(always)]
pub(super) fn lesser<T: PartialOrd>(a: T, b: T) -> T {
    if b < a { b } else { a }
}

/// The larger of two non-NaN values.
#[inline(always)]
pub(super) fn greater<T: PartialOrd>(a: T, b: T) -> T {
    if b > a { b } else { a }
}

// The baseline x86-64 target has no rounding instruction, so f64::floor/ceil/trunc are
// library calls; these do the same with conversions, which matters in the per-row loops.

/// x rounded toward zero; non-finite and huge values pass through unchanged.
pub(super) fn trunc(x: f64) -> f64 {
    if x.abs() < 4.0e15 { x as i64 as f64 } else { x }
}

/// ⌊x⌋ clamped to [lo, hi] (NaN gives lo or 0, whichever is in range).
#[inline(always)]
pub(super) fn floor_i32(x: f64, lo: i32, hi: i32) -> i32 {
    let x = x.clamp(f64::from(lo), f64::from(hi));
    let t = x as i32;
    let t = if f64::from(t) > x { t - 1 } else { t };
    t.clamp(lo, hi)
}

/// ⌈x⌉ clamped to [lo, hi].
#[inline(always)]
pub(super) fn ceil_i32(x: f64, lo: i32, hi: i32) -> i32 {
    let x = x.clamp(f64::from(lo), f64::from(hi));
    let t = x as i32;
    let t = if f64::from(t) < x { t + 1 } else { t };
    t.clamp(lo, hi)
}

/// ⌊x⌋ clamped to [lo, hi], for row and sub-row indices.
pub(super) fn floor_within(x: f64, lo: usize, hi: usize) -> usize {
    let x = x.clamp(lo as f64, hi as f64);
    let t = x as usize;
    t.clamp(lo, hi)
}

/// ⌈x⌉ clamped to [lo, hi], for row and sub-row indices.
pub(super) fn ceil_within(x: f64, lo: usize, hi: usize) -> usize {
    let x = x.clamp(lo as f64, hi as f64);
    let t = x as usize;
    let t = if (t as f64) < x { t + 1 } else { t };
    t.clamp(lo, hi)
}

/// Whether the convex polygon contains the whole band of rows `r0..r1` (all columns
/// `0..width`), given as `[width, r0, r1]`: then it is one flat fill (the playfield square at
/// full zoom, the indicator strip).
pub(super) fn covers_rect(points: &[[f64; 2]], [width, r0, r1]: [f64; 3]) -> bool {
    let n = points.len();
    let twice_area: f64 = (0..n)
        .map(|i| {
            let (p, q) = (points[i], points[(i + 1) % n]);
            p[0] * q[1] - q[0] * p[1]
        })
        .sum();
    if n < 3 || twice_area == 0.0 {
        return false;
    }
    let corners = [[0.0, r0], [width, r0], [width, r1], [0.0, r1]];
    (0..n).all(|i| {
        let (p, q) = (points[i], points[(i + 1) % n]);
        corners.iter().all(|c| {
            let cross = (q[0] - p[0]) * (c[1] - p[1]) - (q[1] - p[1]) * (c[0] - p[0]);
            cross * twice_area >= 0.0
        })
    })
}

/// A polygon's extent, and the x range of its topmost and bottommost vertices.
pub(super) struct Bounds {
    pub(super) x: [f64; 2],
    pub(super) y: [f64; 2],
    pub(super) top_x: [f64; 2],
    pub(super) bottom_x: [f64; 2],
}

impl Bounds {
    /// `None` for an empty polygon or one with a non-finite coordinate.
    fn of(points: &[[f64; 2]]) -> Option<Bounds> {
        let first = *points.first()?;
        let mut b = Bounds {
            x: [first[0]; 2],
            y: [first[1]; 2],
            top_x: [first[0]; 2],
            bottom_x: [first[0]; 2],
        };
        for &[x, y] in points {
            if !(x.is_finite() && y.is_finite()) {
                return None;
            }
            b.x = [b.x[0].min(x), b.x[1].max(x)];
            let (above, below) = (y < b.y[0], y > b.y[1]);
            b.top_x = extreme_x(b.top_x, &mut b.y[0], x, y, above);
            b.bottom_x = extreme_x(b.bottom_x, &mut b.y[1], x, y, below);
        }
        Some(b)
    }
}

impl Bounds {
    /// The sub-rows within `grow` above and below the polygon, which take the x range of
    /// its top and bottom vertices.
    fn caps(&self, grow: f64) -> [Cap; 2] {
        let n = SAMPLES as f64;
        let cap = |y0: f64, y1: f64, x: [f64; 2]| Cap {
            top: y0 * n,
            bottom: y1 * n,
            x,
        };
        [
            cap(self.y[0] - grow, self.y[0], self.top_x),
            cap(self.y[1], self.y[1] + grow, self.bottom_x),
        ]
    }
}

/// Tracks the x range of the vertices at an extreme y: a new extreme restarts it, a tie
/// extends it.
pub(super) fn extreme_x(
    range: [f64; 2],
    extreme: &mut f64,
    x: f64,
    y: f64,
    beyond: bool,
) -> [f64; 2] {
    if beyond {
        *extreme = y;
        [x, x]
    } else if y == *extreme {
        [range[0].min(x), range[1].max(x)]
    } else {
        range
    }
}

/// The biased mean colour of a pixel's samples (and a padding byte), for the ~7% edge
/// pixels that the second pass of [`Coverage::resolve`] visits.
pub(super) fn mean_colour(palette: &Palette, samples: Samples) -> [u8; 4] {
    let sum: u64 = samples
        .to_le_bytes()
        .iter()
        .map(|&idx| palette.packed[usize::from(idx)])
        .sum();
    let half = SAMPLES as u64 / 2;
    let channel = |lane: u32| bias((((sum >> lane) & 0xFFFF) + half) as u16 / SAMPLES as u16);
    [channel(0), channel(16), channel(32), 0]
}
