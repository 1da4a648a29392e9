//! The observation history a policy conditions on.

use std::collections::VecDeque;

/// Appends `item` to a history of `n` entries, repeating the first one until it is full (the
/// first frame of an episode stands in for the frames before it, as the reference pads).
pub fn push_filled<T: Clone>(history: &mut VecDeque<T>, item: T, n: usize) {
    while history.len() + 1 < n {
        history.push_back(item.clone());
    }
    history.push_back(item);
    while history.len() > n {
        history.pop_front();
    }
}
