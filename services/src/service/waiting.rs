//! The parts of clips that wait, by clip id, for the rest of their clip from another input.
//!
//! A part whose partner was skipped upstream (a buffer that stayed full, a service down when
//! the clip passed) would wait for ever, and a long streaming run would keep one for every clip
//! it lost. Once more than [`MAX_WAITING`] parts wait, those that [`OVERTAKEN_BY`] later clips
//! have overtaken are dropped, oldest first, and the drop logged. Time is no guide: a clip's
//! true frames wait at the scorer for as long as the sampler's backlog takes, and a swapped-out
//! sampler still finishes its clips while its replacement overtakes them.

use std::collections::BTreeMap;

/// Later clips that must complete before a waiting part can count as an orphan.
pub const OVERTAKEN_BY: usize = 16;
/// Parts that may wait before orphans are dropped: far more than the clips a pipeline holds in
/// its buffers and queues, and at most tens of MB (a `paper` clip's frames are 96 KiB).
pub const MAX_WAITING: usize = 256;

/// Parts of clips by clip id, each with how many later clips have completed since it came.
pub struct Waiting<V> {
    /// What waits, for the log: "context frames", "a prediction", ...
    what: &'static str,
    parts: BTreeMap<u64, Part<V>>,
}

struct Part<V> {
    value: V,
    overtaken: usize,
}

impl<V> Waiting<V> {
    pub fn new(what: &'static str) -> Self {
        Self { what, parts: BTreeMap::new() }
    }

    /// Keeps `value` for `clip`, in place of one it had.
    pub fn insert(&mut self, clip: u64, value: V) {
        self.parts.insert(clip, Part { value, overtaken: 0 });
    }

    /// The part of `clip`, made with `make` if it has none.
    pub fn get_or_insert_with(&mut self, clip: u64, make: impl FnOnce() -> V) -> &mut V {
        &mut self.parts.entry(clip).or_insert_with(|| Part { value: make(), overtaken: 0 }).value
    }

    pub fn remove(&mut self, clip: u64) -> Option<V> {
        self.parts.remove(&clip).map(|p| p.value)
    }

    pub fn contains(&self, clip: u64) -> bool {
        self.parts.contains_key(&clip)
    }

    /// The clips waiting, in ascending order.
    pub fn clips(&self) -> impl Iterator<Item = u64> + '_ {
        self.parts.keys().copied()
    }

    /// Each waiting clip and its part, in ascending order.
    pub fn iter(&self) -> impl Iterator<Item = (u64, &V)> {
        self.parts.iter().map(|(&c, p)| (c, &p.value))
    }

    pub fn len(&self) -> usize {
        self.parts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.parts.is_empty()
    }

    /// Clip `done` has completed: each part of an earlier clip is overtaken once more. Past
    /// [`MAX_WAITING`] parts, drops the orphans, oldest first, and returns their clips.
    pub fn completed(&mut self, done: u64) -> Vec<u64> {
        for p in self.parts.range_mut(..done).map(|(_, p)| p) {
            p.overtaken += 1;
        }
        let excess = self.parts.len().saturating_sub(MAX_WAITING);
        if excess == 0 {
            return Vec::new();
        }
        let orphans: Vec<u64> = self
            .parts
            .iter()
            .filter(|(_, p)| p.overtaken >= OVERTAKEN_BY)
            .map(|(&c, _)| c)
            .take(excess)
            .collect();
        for clip in &orphans {
            self.parts.remove(clip);
        }
        if !orphans.is_empty() {
            tracing::warn!(
                clips = ?orphans,
                "dropped {} that {OVERTAKEN_BY} later clips overtook, with {MAX_WAITING} waiting: the rest of their clip was skipped upstream",
                self.what
            );
        }
        orphans
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `MAX_WAITING` parts of clips 1000.., which nothing overtakes.
    fn full() -> Waiting<u64> {
        let mut w = Waiting::new("test parts");
        for c in 1000..1000 + MAX_WAITING as u64 {
            w.insert(c, c);
        }
        w
    }

    #[test]
    fn orphans_go_oldest_first_once_too_many_parts_wait() {
        let mut w = full();
        w.insert(3, 3);
        for done in 6..6 + OVERTAKEN_BY as u64 - 1 {
            assert!(w.completed(done).is_empty(), "dropped after {done}");
        }
        w.insert(5, 5);
        // Two parts too many: clip 3, overtaken 16 times, goes; clip 5 and the later clips stay.
        assert_eq!(w.completed(30), vec![3]);
        assert!(!w.contains(3) && w.contains(5) && w.contains(1000));
        assert_eq!(w.len(), MAX_WAITING + 1);
        for done in 31..31 + OVERTAKEN_BY as u64 - 2 {
            assert!(w.completed(done).is_empty(), "dropped after {done}");
        }
        assert_eq!(w.completed(100), vec![5]);
        assert_eq!(w.len(), MAX_WAITING);
    }

    #[test]
    fn however_long_overtaken_nothing_goes_while_few_parts_wait() {
        let mut w = Waiting::new("test parts");
        w.insert(1, 'a');
        for done in 2..2 + 4 * OVERTAKEN_BY as u64 {
            assert!(w.completed(done).is_empty());
        }
        assert!(w.contains(1), "a slow partner, not a lost one");
    }

    #[test]
    fn a_part_replaced_starts_again() {
        let mut w = full();
        w.insert(1, 0);
        for done in 2..2 + OVERTAKEN_BY as u64 - 1 {
            w.completed(done);
        }
        w.insert(1, 1);
        w.insert(2, 2);
        assert!(w.completed(50).is_empty(), "the count began again at the new part");
        assert_eq!(w.remove(1), Some(1));
        assert_eq!(w.len(), MAX_WAITING + 1);
    }
}
