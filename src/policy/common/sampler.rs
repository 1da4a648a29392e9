//! The sequence sampler of the reference (`common/sampler.py`): fixed-length windows over
//! concatenated episodes, one per frame, padded by repeating an episode's first or last frame.
//!
//! With sequence length H, `pad_before = n_obs - 1` and `pad_after = n_action - 1`, a window may start
//! up to `pad_before` frames before an episode and end up to `pad_after` frames after it.

/// One window: frames `buffer_start..buffer_end` of the concatenated data fill positions
/// `sample_start..sample_end` of the H-frame sample; positions before and after repeat the edge frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub buffer_start: usize,
    pub buffer_end: usize,
    pub sample_start: usize,
    pub sample_end: usize,
}

/// Windows for episodes ending (exclusive, cumulative) at `episode_ends`.
pub fn windows(
    episode_ends: &[usize],
    sequence_length: usize,
    pad_before: usize,
    pad_after: usize,
) -> Vec<Window> {
    let pad_before = pad_before.min(sequence_length.saturating_sub(1)) as i64;
    let pad_after = pad_after.min(sequence_length.saturating_sub(1)) as i64;
    let h = sequence_length as i64;
    let mut out = Vec::new();
    let mut start = 0usize;
    for &end in episode_ends {
        let (s, e) = (start as i64, end as i64);
        let len = e - s;
        for idx in -pad_before..=(len - h + pad_after) {
            let buffer_start = idx.max(0) + s;
            let buffer_end = (idx + h).min(len) + s;
            let start_offset = buffer_start - (idx + s);
            let end_offset = (idx + h + s) - buffer_end;
            out.push(Window {
                buffer_start: buffer_start as usize,
                buffer_end: buffer_end as usize,
                sample_start: start_offset as usize,
                sample_end: (h - end_offset) as usize,
            });
        }
        start = end;
    }
    out
}

/// The frame index of every position of a window (edge frames repeated into the padding).
pub fn window_frames(w: &Window, sequence_length: usize) -> Vec<usize> {
    (0..sequence_length)
        .map(|k| {
            if k < w.sample_start {
                w.buffer_start
            } else if k >= w.sample_end {
                w.buffer_end - 1
            } else {
                w.buffer_start + (k - w.sample_start)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_window_per_frame_with_edge_padding() {
        // iDP3: H = 16, pad_before = 1, pad_after = 14; an episode of 20 frames.
        let w = windows(&[20], 16, 1, 14);
        assert_eq!(w.len(), 20, "one sample per frame");
        assert_eq!(
            window_frames(&w[0], 16)[..3],
            [0, 0, 1],
            "starts one frame before, repeating frame 0"
        );
        let last = window_frames(&w[19], 16);
        assert_eq!(last[0], 18);
        assert!(
            last[2..].iter().all(|&f| f == 19),
            "the end repeats the last frame"
        );
        // Windows never cross episodes.
        let two = windows(&[10, 25], 16, 1, 14);
        assert_eq!(two.len(), 25);
        for win in &two {
            let frames = window_frames(win, 16);
            let first_ep = frames[0] < 10;
            assert!(frames.iter().all(|&f| (f < 10) == first_ep), "{frames:?}");
        }
    }
}
