//! [`row_spans`] and [`sample_mask`] written with AVX2 intrinsics: the same operations in
//! the same order (no FMA), so the same bits, in a few vector instructions per edge.

use super::coverage::{
    Cap, Edge, Mask, RowBand, RowSpans, SAMPLE_X32, SAMPLES, Samples, meets_lines, sub_row_lines,
};
use super::palette::Palette;
use std::arch::x86_64::*;

/// Half a row's sub-row lanes.
pub(super) const HALF: usize = SAMPLES / 2;

/// Where each of the half-row lanes `lines` owned by [top, bottom) gets `x_left` and
/// `x_right` folded into `left` (min) and `right` (max).
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn cross(
    lines: __m256d,
    [top, bottom]: [f64; 2],
    [x_left, x_right]: [__m256d; 2],
    [left, right]: &mut [__m256d; 2],
) {
    let owned = _mm256_and_pd(
        _mm256_cmp_pd::<_CMP_LE_OQ>(_mm256_set1_pd(top), lines),
        _mm256_cmp_pd::<_CMP_LT_OQ>(lines, _mm256_set1_pd(bottom)),
    );
    *left = _mm256_blendv_pd(*left, _mm256_min_pd(x_left, *left), owned);
    *right = _mm256_blendv_pd(*right, _mm256_max_pd(x_right, *right), owned);
}

/// [`super::row_spans`] for row `r`, its lanes in two halves of four.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn row_spans(r: usize, edges: &[Edge], caps: &[Cap], band: &RowBand) -> RowSpans {
    let lines = sub_row_lines(r);
    // SAFETY: `lines` holds 2·HALF values.
    let l = unsafe {
        [
            _mm256_loadu_pd(lines.as_ptr()),
            _mm256_loadu_pd(lines.as_ptr().add(HALF)),
        ]
    };
    let eighth = _mm256_set1_pd(1.0 / SAMPLES as f64);
    let y = l.map(|l| _mm256_mul_pd(l, eighth));
    let mut spans = [[
        _mm256_set1_pd(f64::INFINITY),
        _mm256_set1_pd(f64::NEG_INFINITY),
    ]; 2];
    for e in edges
        .iter()
        .filter(|e| meets_lines(&lines, e.top, e.bottom))
    {
        let (x0, y0, slope) = (
            _mm256_set1_pd(e.x0),
            _mm256_set1_pd(e.y0),
            _mm256_set1_pd(e.slope),
        );
        for h in 0..2 {
            let x = _mm256_add_pd(x0, _mm256_mul_pd(_mm256_sub_pd(y[h], y0), slope));
            cross(l[h], [e.top, e.bottom], [x, x], &mut spans[h]);
        }
    }
    for c in caps.iter().filter(|c| meets_lines(&lines, c.top, c.bottom)) {
        let x = [_mm256_set1_pd(c.x[0]), _mm256_set1_pd(c.x[1])];
        for h in 0..2 {
            cross(l[h], [c.top, c.bottom], x, &mut spans[h]);
        }
    }
    let grow = _mm_set1_ps(band.grow);
    let left = spans.map(|[l, _]| _mm_sub_ps(_mm256_cvtpd_ps(l), grow));
    let right = spans.map(|[_, r]| _mm_add_ps(_mm256_cvtpd_ps(r), grow));
    let extremes = [
        horizontal(_mm_min_ps(left[0], left[1]), _mm_min_ps),
        horizontal(_mm_max_ps(right[0], right[1]), _mm_max_ps),
        horizontal(_mm_max_ps(left[0], left[1]), _mm_max_ps),
        horizontal(_mm_min_ps(right[0], right[1]), _mm_min_ps),
    ];
    let mut out = RowSpans {
        left: [0.0; SAMPLES],
        right: [0.0; SAMPLES],
        columns: columns(extremes, band.width),
    };
    // SAFETY: each array holds 2·HALF f32s.
    unsafe {
        for h in 0..2 {
            _mm_storeu_ps(out.left.as_mut_ptr().add(h * HALF), left[h]);
            _mm_storeu_ps(out.right.as_mut_ptr().add(h * HALF), right[h]);
        }
    }
    out
}

/// [`super::span_columns`] of the extremes (left min, right max, left max, right min)
/// in one vector: ceil, floor, ceil, floor of the sample-offset shifted values, then the
/// clamps. Rounding in f32 gives the integers rounding in f64 would, and clamping
/// before or after rounding to integer bounds is the same.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn columns(
    [left_min, right_max, left_max, right_min]: [f32; 4],
    width: i32,
) -> [i32; 4] {
    use super::coverage::{SAMPLE_X_MAX, SAMPLE_X_MIN};
    let v = _mm_sub_ps(
        _mm_setr_ps(left_min, right_max, left_max, right_min),
        _mm_setr_ps(SAMPLE_X_MAX, SAMPLE_X_MIN, SAMPLE_X_MIN, SAMPLE_X_MAX),
    );
    let up = _mm_round_ps::<{ _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC }>(v);
    let down = _mm_round_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(v);
    let rounded = _mm_blend_ps::<0b1010>(up, down);
    let w = width as f32;
    let clamped = _mm_max_ps(
        _mm_min_ps(rounded, _mm_setr_ps(w, w - 1.0, w, w - 1.0)),
        _mm_setr_ps(0.0, -1.0, 0.0, -1.0),
    );
    let mut out = [0; 4];
    // SAFETY: `out` holds four i32s.
    unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), _mm_cvttps_epi32(clamped)) };
    out
}

/// `op` (min or max) over the four lanes of `v`.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn horizontal(v: __m128, op: unsafe fn(__m128, __m128) -> __m128) -> f32 {
    // SAFETY: `op` is an SSE intrinsic, and SSE is part of AVX2.
    unsafe {
        let v = op(v, _mm_movehl_ps(v, v));
        _mm_cvtss_f32(op(v, _mm_shuffle_ps::<0b01>(v, v)))
    }
}

/// [`super::sample_mask`] for pixel `c`.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn sample_mask(left: [f32; SAMPLES], right: [f32; SAMPLES], c: i32) -> Mask {
    // SAFETY: the arrays hold SAMPLES (8) f32s, one AVX vector each.
    let (left, right, offsets) = unsafe {
        (
            _mm256_loadu_ps(left.as_ptr()),
            _mm256_loadu_ps(right.as_ptr()),
            _mm256_loadu_ps(SAMPLE_X32.as_ptr()),
        )
    };
    let x = _mm256_add_ps(_mm256_set1_ps(c as f32), offsets);
    let inside = _mm256_and_ps(
        _mm256_cmp_ps::<_CMP_LE_OQ>(left, x),
        _mm256_cmp_ps::<_CMP_LE_OQ>(x, right),
    );
    _mm256_movemask_ps(inside) as Mask
}

/// Palette entries [`flat_colours`] can look up: two 16-byte `pshufb` tables a channel.
pub(super) const FLAT_COLOURS: usize = 32;

/// Where byte `i` of output vector `k` (of a 16-pixel, 48-byte group) comes from in the
/// plane of channel `c`: pixel (16k + i) / 3 if (16k + i) mod 3 = c, else nothing (0x80).
pub(super) const INTERLEAVE: [[[i8; 16]; 3]; 3] = {
    let mut t = [[[i8::MIN; 16]; 3]; 3];
    let mut k = 0;
    while k < 3 {
        let mut i = 0;
        while i < 16 {
            let j = 16 * k + i;
            t[k][j % 3][i] = (j / 3) as i8;
            i += 1;
        }
        k += 1;
    }
    t
};

/// [`super::flat_colours`] for the first whole groups of 16 pixels, which it returns the
/// length of. Each channel's plane is two `pshufb` lookups (indices 0–15 and 16–31; the
/// other half and [`super::EDGE`] give 0, which the edge pass overwrites), and the three
/// planes are interleaved into RGB, three `pshufb`s per 16-byte store. `palette` must hold at
/// most [`FLAT_COLOURS`] colours.
#[target_feature(enable = "avx2")]
pub(super) fn flat_colours(palette: &Palette, flat: &[u8], out: &mut [u8]) -> usize {
    debug_assert!(palette.len <= FLAT_COLOURS);
    let tables = channel_tables(|i| palette.biased[i]);
    // SAFETY: each pattern holds 16 bytes.
    let picks: [[__m128i; 3]; 3] = std::array::from_fn(|k| {
        std::array::from_fn(|c| unsafe { _mm_loadu_si128(INTERLEAVE[k][c].as_ptr().cast()) })
    });
    let groups = flat.len().min(out.len() / 3) / 16;
    for g in 0..groups {
        // SAFETY: group g's 16 indices and 48 output bytes are in bounds (`groups`).
        let idx = unsafe { _mm_loadu_si128(flat.as_ptr().add(16 * g).cast()) };
        let planes = look_up(&tables, idx);
        for (k, pick) in picks.iter().enumerate() {
            let rgb = _mm_or_si128(
                _mm_or_si128(
                    _mm_shuffle_epi8(planes[0], pick[0]),
                    _mm_shuffle_epi8(planes[1], pick[1]),
                ),
                _mm_shuffle_epi8(planes[2], pick[2]),
            );
            // SAFETY: as above.
            unsafe { _mm_storeu_si128(out.as_mut_ptr().add(48 * g + 16 * k).cast(), rgb) };
        }
    }
    16 * groups
}

/// A channel's palette lookup: colours 0–15 and 16–31 as two `pshufb` tables.
pub(super) type ChannelTable = [__m128i; 2];

/// The lookup tables of the three channels of `colour(i)` for palette slots 0–31.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn channel_tables(colour: impl Fn(usize) -> [u8; 4]) -> [ChannelTable; 3] {
    let colours: [[u8; 4]; FLAT_COLOURS] = std::array::from_fn(colour);
    std::array::from_fn(|c| {
        std::array::from_fn(|half| {
            let bytes: [u8; 16] = std::array::from_fn(|i| colours[16 * half + i][c]);
            // SAFETY: `bytes` holds 16 bytes.
            unsafe { _mm_loadu_si128(bytes.as_ptr().cast()) }
        })
    })
}

/// Each channel of the palette colours of the 16 indices in `idx` (0 for an index past
/// 31, such as [`super::EDGE`]). Indices ≥ 16 saturate past 0x7F for the low table and
/// indices < 16 wrap past it for the high one: a set top bit makes `pshufb` give 0.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn look_up(tables: &[ChannelTable; 3], idx: __m128i) -> [__m128i; 3] {
    let low = _mm_adds_epu8(idx, _mm_set1_epi8(0x70));
    let high = _mm_sub_epi8(idx, _mm_set1_epi8(16));
    std::array::from_fn(|c| {
        _mm_or_si128(
            _mm_shuffle_epi8(tables[c][0], low),
            _mm_shuffle_epi8(tables[c][1], high),
        )
    })
}

/// [`super::mean_colour`] for the edge pixels `pixels`, two at a time: their 16 sample
/// indices looked up per channel, each pixel's 8 values summed with one `psadbw`, then
/// rounded, divided and biased in the vector. `palette` must hold at most
/// [`FLAT_COLOURS`] colours and every pixel of `pixels` must have an output pixel.
#[target_feature(enable = "avx2")]
pub(super) fn edge_colours(
    palette: &Palette,
    samples: &[Samples],
    mut pixels: impl Iterator<Item = usize>,
    out: &mut [u8],
) {
    debug_assert!(palette.len <= FLAT_COLOURS);
    let tables = channel_tables(|i| {
        let raw = palette.packed[i];
        [raw as u8, (raw >> 16) as u8, (raw >> 32) as u8, 0]
    });
    let (half, bias) = (_mm_set1_epi64x(SAMPLES as i64 / 2), _mm_set1_epi8(2));
    while let Some(first) = pixels.next() {
        let second = pixels.next();
        let pair = _mm_set_epi64x(
            samples[second.unwrap_or(first)] as i64,
            samples[first] as i64,
        );
        let [r, g, b] = look_up(&tables, pair).map(|plane| {
            let sum = _mm_sad_epu8(plane, _mm_setzero_si128());
            let mean = _mm_srli_epi64::<3>(_mm_add_epi64(sum, half));
            _mm_subs_epu8(mean, bias)
        });
        let rgb = _mm_or_si128(
            _mm_or_si128(r, _mm_slli_epi64::<8>(g)),
            _mm_slli_epi64::<16>(b),
        );
        let lanes = [_mm_cvtsi128_si64(rgb), _mm_extract_epi64::<1>(rgb)];
        for (i, lane) in std::iter::once(first).chain(second).zip(lanes) {
            out[3 * i..3 * i + 3].copy_from_slice(&lane.to_le_bytes()[..3]);
        }
    }
}
