//! Topic names of the dataflow (`../shared/DESIGN.md` §2).
//!
//! A topic is written `sensor/emg`; its iceoryx2 services are named `mmsim/sensor/emg` under the
//! run's prefix, one publish-subscribe service for the data and one event service for wake-ups.

use crate::modality::Modality;

pub const VIDEO_CONTEXT: &str = "video/context";
pub const VIDEO_TRUTH: &str = "video/truth";
pub const VIDEO_PREDICTED: &str = "video/predicted";
pub const CONDITION: &str = "condition";
pub const METRICS: &str = "metrics";
/// Per-service statistics (JSON), read by `mmsim top` and the supervisor's live view.
pub const STATS: &str = "control/stats";

/// Matches every topic in a service's `inputs`.
pub const WILDCARD: &str = "*";

pub fn sensor(m: Modality) -> String {
    format!("sensor/{m}")
}

pub fn feature(m: Modality) -> String {
    format!("feature/{m}")
}

/// The iceoryx2 service name of a topic.
pub fn service_name(topic: &str) -> String {
    format!("mmsim/{topic}")
}

/// What a topic carries, decided by its name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TopicKind {
    Sensor(Modality),
    Feature(Modality),
    VideoContext,
    VideoTruth,
    VideoPredicted,
    Condition,
    Metrics,
    Stats,
    /// A topic outside mmsim's vocabulary (for example between diagnostic services).
    Other,
}

impl TopicKind {
    pub fn of(topic: &str) -> TopicKind {
        if let Some(m) = topic.strip_prefix("sensor/") {
            return m.parse().map_or(TopicKind::Other, TopicKind::Sensor);
        }
        if let Some(m) = topic.strip_prefix("feature/") {
            return m.parse().map_or(TopicKind::Other, TopicKind::Feature);
        }
        match topic {
            VIDEO_CONTEXT => TopicKind::VideoContext,
            VIDEO_TRUTH => TopicKind::VideoTruth,
            VIDEO_PREDICTED => TopicKind::VideoPredicted,
            CONDITION => TopicKind::Condition,
            METRICS => TopicKind::Metrics,
            STATS => TopicKind::Stats,
            _ => TopicKind::Other,
        }
    }
}

/// Checks that `topic` is a usable name: non-empty segments of `[a-z0-9_-]` separated by `/`.
pub fn is_valid_name(topic: &str) -> bool {
    !topic.is_empty()
        && topic.split('/').all(|seg| {
            !seg.is_empty()
                && seg.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_follow_names() {
        assert_eq!(TopicKind::of(&sensor(Modality::Emg)), TopicKind::Sensor(Modality::Emg));
        assert_eq!(TopicKind::of(&feature(Modality::HandForce)), TopicKind::Feature(Modality::HandForce));
        assert_eq!(TopicKind::of("sensor/smell"), TopicKind::Other);
        assert_eq!(TopicKind::of(CONDITION), TopicKind::Condition);
    }

    #[test]
    fn names_are_checked() {
        assert!(is_valid_name("sensor/emg"));
        assert!(!is_valid_name("sensor//emg"));
        assert!(!is_valid_name("Sensor/EMG"));
        assert!(!is_valid_name(""));
    }
}
