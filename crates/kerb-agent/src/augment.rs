//! Random shifts of replayed states, the augmentation of DrQ (Kostrikov, Yarats and Fergus,
//! "Image Augmentation Is All You Need", 2020): each state of a drawn batch, and each next
//! state on its own, is padded by `pad` pixels that repeat its edge and cropped back to its
//! size at a random offset, so the Q-network sees the same scene a few pixels off and cannot
//! fit the exact pixel positions of the frames it has replayed.
//!
//! The offsets are drawn on the agent's generator, in batch order, before the batch is split
//! into shards; applying them is pure, so any shard on any thread shifts its rows to the same
//! bits.

use kerb_env::Pcg64;

/// Where one state's crop starts inside its padded copy: 0..=2·pad on each axis, `pad` being
/// no shift at all.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Shift {
    /// Rows down.
    pub rows: u8,
    /// Columns right.
    pub cols: u8,
}

/// The offsets of a batch of `len` transitions: per transition, its state's then its next
/// state's, each drawn rows first. No draw at all when `pad` is 0, so a run without shifts
/// keeps the generator's sequence.
pub fn draw_shifts(pad: usize, len: usize, rng: &mut Pcg64, out: &mut Vec<[Shift; 2]>) {
    out.clear();
    if pad == 0 {
        return;
    }
    let span = (2 * pad + 1) as u32;
    let mut draw = || Shift {
        rows: rng.below(span) as u8,
        cols: rng.below(span) as u8,
    };
    for _ in 0..len {
        let state = draw();
        let next = draw();
        out.push([state, next]);
    }
}

/// The shape of the states a batch holds: `channels` planes of `height` × `width` bytes each.
#[derive(Clone, Copy, Debug)]
pub struct Planes {
    /// Planes per state (stacked frames).
    pub channels: usize,
    /// Rows per plane.
    pub height: usize,
    /// Columns per plane.
    pub width: usize,
}

impl Planes {
    fn state_len(&self) -> usize {
        self.channels * self.height * self.width
    }
}

/// Shifts each state of `states` (consecutive rows of `planes`' size) by its offset, every
/// plane of a state alike; `scratch` holds one plane's copy.
pub fn shift_states(
    states: &mut [u8],
    planes: Planes,
    pad: usize,
    shifts: impl IntoIterator<Item = Shift>,
    scratch: &mut Vec<u8>,
) {
    let plane_len = planes.height * planes.width;
    for (state, shift) in states.chunks_exact_mut(planes.state_len()).zip(shifts) {
        if shift.rows as usize == pad && shift.cols as usize == pad {
            continue;
        }
        for plane in state.chunks_exact_mut(plane_len) {
            scratch.clear();
            scratch.extend_from_slice(plane);
            shift_plane(scratch, plane, planes.width, pad, shift);
        }
    }
}

/// `out[r][c] = source[clamp(r + rows − pad)][clamp(c + cols − pad)]`: the crop of the
/// edge-padded source at the shift's offset.
fn shift_plane(source: &[u8], out: &mut [u8], width: usize, pad: usize, shift: Shift) {
    let height = source.len() / width;
    let moved = |at: usize, by: u8, len: usize| (at + by as usize).saturating_sub(pad).min(len - 1);
    for (r, row) in out.chunks_exact_mut(width).enumerate() {
        let from = moved(r, shift.rows, height) * width;
        let source_row = &source[from..from + width];
        for (c, pixel) in row.iter_mut().enumerate() {
            *pixel = source_row[moved(c, shift.cols, width)];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PLANES: Planes = Planes {
        channels: 2,
        height: 3,
        width: 4,
    };

    fn numbered() -> Vec<u8> {
        (0..PLANES.state_len() as u8).collect()
    }

    #[test]
    fn the_centre_offset_changes_nothing_and_the_edges_repeat() {
        let mut state = numbered();
        let centre = Shift { rows: 1, cols: 1 };
        shift_states(&mut state, PLANES, 1, [centre], &mut Vec::new());
        assert_eq!(state, numbered());

        // One row up and one column left: the first row and column repeat.
        let mut state = numbered();
        shift_states(&mut state, PLANES, 1, [Shift::default()], &mut Vec::new());
        assert_eq!(
            &state[..12],
            &[0, 0, 1, 2, 0, 0, 1, 2, 4, 4, 5, 6],
            "the first plane"
        );
        assert_eq!(&state[12..16], &[12, 12, 13, 14], "the second plane alike");

        // One row down and one column right: the last row and column repeat.
        let mut state = numbered();
        let far = Shift { rows: 2, cols: 2 };
        shift_states(&mut state, PLANES, 1, [far], &mut Vec::new());
        assert_eq!(&state[..12], &[5, 6, 7, 7, 9, 10, 11, 11, 9, 10, 11, 11]);
    }

    #[test]
    fn each_state_of_a_batch_takes_its_own_offset() {
        let mut states = [numbered(), numbered()].concat();
        let shifts = [Shift { rows: 1, cols: 1 }, Shift { rows: 2, cols: 1 }];
        shift_states(&mut states, PLANES, 1, shifts, &mut Vec::new());
        assert_eq!(&states[..24], &numbered()[..], "the first is unshifted");
        assert_eq!(&states[24..32], &[4, 5, 6, 7, 8, 9, 10, 11]);
    }

    #[test]
    fn offsets_span_the_padding_and_none_are_drawn_without_it() {
        let mut rng = Pcg64::from_seed(7);
        let untouched = rng;
        let mut shifts = Vec::new();
        draw_shifts(0, 32, &mut rng, &mut shifts);
        assert!(shifts.is_empty());
        assert_eq!(rng, untouched, "no draw without padding");

        draw_shifts(4, 500, &mut rng, &mut shifts);
        assert_eq!(shifts.len(), 500);
        let all: Vec<u8> = shifts
            .iter()
            .flat_map(|pair| pair.iter().flat_map(|s| [s.rows, s.cols]))
            .collect();
        assert_eq!(all.iter().max(), Some(&8));
        assert_eq!(all.iter().min(), Some(&0));
        assert_ne!(
            shifts[0][0], shifts[0][1],
            "a next state draws its own offset"
        );
    }
}
