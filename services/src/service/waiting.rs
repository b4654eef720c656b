//! The parts of clips that wait, by clip id, for the rest of their clip from another input.
//!
//! A part whose partner was skipped upstream (a buffer that stayed full, a service down when
//! the clip passed) would wait for ever, and a long streaming run would keep one for every clip
//! it lost. Clips complete in nearly ascending order, so a part that [`OVERTAKEN_BY`] later
//! clips have overtaken, and that has waited longer than anything upstream may hold a clip back,
//! is an orphan: it is dropped, and the drop logged.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Later clips that must complete before a waiting part can count as an orphan.
pub const OVERTAKEN_BY: usize = 16;

/// Parts of clips by clip id, each with when it came and how many later clips have completed
/// since.
pub struct Waiting<V> {
    /// What waits, for the log: "context frames", "a prediction", ...
    what: &'static str,
    /// How long upstream may hold a clip's other part back (a fusion deadline, a stall).
    patience: Duration,
    parts: BTreeMap<u64, Part<V>>,
}

struct Part<V> {
    value: V,
    since: Instant,
    overtaken: usize,
}

impl<V> Waiting<V> {
    pub fn new(what: &'static str, patience: Duration) -> Self {
        Self { what, patience, parts: BTreeMap::new() }
    }

    /// Keeps `value` for `clip`, in place of one it had.
    pub fn insert(&mut self, clip: u64, value: V) {
        self.parts.insert(clip, Part { value, since: Instant::now(), overtaken: 0 });
    }

    /// The part of `clip`, made with `make` if it has none.
    pub fn get_or_insert_with(&mut self, clip: u64, make: impl FnOnce() -> V) -> &mut V {
        &mut self
            .parts
            .entry(clip)
            .or_insert_with(|| Part { value: make(), since: Instant::now(), overtaken: 0 })
            .value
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

    /// Each waiting clip, its part and when the part came.
    pub fn iter(&self) -> impl Iterator<Item = (u64, &V, Instant)> {
        self.parts.iter().map(|(&c, p)| (c, &p.value, p.since))
    }

    pub fn len(&self) -> usize {
        self.parts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.parts.is_empty()
    }

    /// Clip `done` has completed: each part of an earlier clip is overtaken once more. Drops and
    /// returns the orphans.
    pub fn completed(&mut self, done: u64) -> Vec<u64> {
        let now = Instant::now();
        let mut orphans = Vec::new();
        for (&clip, p) in self.parts.range_mut(..done) {
            p.overtaken += 1;
            if p.overtaken >= OVERTAKEN_BY && now - p.since >= self.patience {
                orphans.push(clip);
            }
        }
        for clip in &orphans {
            self.parts.remove(clip);
        }
        if !orphans.is_empty() {
            tracing::warn!(
                clips = ?orphans,
                "dropped {} that waited {:?} and {OVERTAKEN_BY} later clips for the rest of their clip, which was skipped upstream",
                self.what,
                self.patience
            );
        }
        orphans
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_part_overtaken_by_enough_later_clips_after_its_patience_is_dropped() {
        let mut w = Waiting::new("test parts", Duration::ZERO);
        w.insert(3, "orphan");
        w.insert(40, "ahead");
        for done in 4..4 + OVERTAKEN_BY as u64 - 1 {
            assert!(w.completed(done).is_empty(), "dropped after {done}");
        }
        assert_eq!(w.completed(30), vec![3]);
        assert!(!w.contains(3));
        // A later part is not overtaken by the clips before it.
        assert_eq!(w.clips().collect::<Vec<_>>(), vec![40]);
    }

    #[test]
    fn a_part_within_its_patience_stays() {
        let mut w = Waiting::new("test parts", Duration::from_secs(3600));
        w.insert(1, 'a');
        for done in 2..2 + 2 * OVERTAKEN_BY as u64 {
            assert!(w.completed(done).is_empty());
        }
        assert!(w.contains(1), "not yet waited its patience");
    }

    #[test]
    fn a_part_replaced_or_taken_starts_again() {
        let mut w = Waiting::new("test parts", Duration::ZERO);
        w.insert(1, 0);
        for done in 2..2 + OVERTAKEN_BY as u64 - 1 {
            w.completed(done);
        }
        w.insert(1, 1);
        assert!(w.completed(50).is_empty(), "the count began again at the new part");
        assert_eq!(w.remove(1), Some(1));
        assert!(w.is_empty());
    }
}
