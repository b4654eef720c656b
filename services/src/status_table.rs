//! The text tables of a run's state: services, then per-topic rates, hop latencies and skips
//! (`mmsim up`'s live view, `mmsim ps`, `mmsim top`).

use std::collections::BTreeMap;

use crate::service::ServiceStats;
use crate::supervisor::{RunState, ServiceStatus};

/// Per (topic, subscriber): rate, count, hop latencies, and the samples its publishers skipped
/// because the subscriber's buffer stayed full. A subscriber that is gone but was skipped keeps
/// a row with its skips alone.
pub fn render_topics<'a>(stats: impl Iterator<Item = &'a ServiceStats> + Clone) -> String {
    let mut skipped = BTreeMap::<(&str, &str), u64>::new();
    for s in stats.clone() {
        for (topic, sub, n) in &s.skipped {
            *skipped.entry((topic, sub)).or_default() += n;
        }
    }
    let mut out = format!(
        "{:<22} {:<22} {:>9} {:>10} {:>12} {:>12} {:>8}\n",
        "TOPIC", "SUBSCRIBER", "RATE Hz", "COUNT", "HOP p50 µs", "HOP p99 µs", "SKIPPED"
    );
    for s in stats {
        for t in &s.inputs {
            let skips = skipped.remove(&(t.topic.as_str(), s.instance.as_str())).unwrap_or(0);
            out.push_str(&format!(
                "{:<22} {:<22} {:>9.1} {:>10} {:>12.1} {:>12.1} {:>8}\n",
                t.topic, s.instance, t.rate_hz, t.count, t.hop_p50_us, t.hop_p99_us, skips
            ));
        }
    }
    for ((topic, sub), n) in skipped {
        out.push_str(&format!(
            "{topic:<22} {sub:<22} {:>9} {:>10} {:>12} {:>12} {n:>8}\n",
            "-", "-", "-", "-"
        ));
    }
    out
}

/// The live view `mmsim up` prints once a second.
pub fn print_live(state: &RunState) {
    let mut out = String::new();
    out.push_str("\x1b[2J\x1b[H");
    out.push_str(&render_table(state));
    eprint!("{out}");
}

/// Services, then per-topic rates and hop latencies, as text.
pub fn render_table(state: &RunState) -> String {
    let mut out = format!("mmsim run {}\n\n", state.run_id);
    out.push_str(&render_services(&state.services));
    out.push('\n');
    out.push_str(&render_topics(state.stats.values()));
    out
}

/// One row per service: instance, kind, state, pid, restarts and how its last process ended.
pub fn render_services(services: &[ServiceStatus]) -> String {
    let row = |cells: [&str; 6]| {
        let [a, b, c, d, e, f] = cells;
        format!("{a:<22} {b:<15} {c:<11} {d:>8} {e:>8}  {f}\n")
    };
    let mut out = row(["SERVICE", "KIND", "STATE", "PID", "RESTARTS", "LAST EXIT"]);
    for s in services {
        let state = format!("{:?}", s.state).to_lowercase();
        let pid = s.pid.map_or("-".into(), |p| p.to_string());
        let restarts = s.restarts.to_string();
        out.push_str(&row([
            &s.instance,
            &s.kind,
            &state,
            &pid,
            &restarts,
            s.last_exit.as_deref().unwrap_or_default(),
        ]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::TopicStats;

    fn stats(instance: &str, inputs: &[&str], skipped: &[(&str, &str, u64)]) -> ServiceStats {
        ServiceStats {
            service: instance.into(),
            instance: instance.into(),
            pid: 1,
            inputs: inputs
                .iter()
                .map(|t| TopicStats {
                    topic: t.to_string(),
                    count: 7,
                    rate_hz: 1.0,
                    hop_p50_us: 1.0,
                    hop_p99_us: 2.0,
                })
                .collect(),
            sent: vec![],
            skipped: skipped.iter().map(|(t, s, n)| (t.to_string(), s.to_string(), *n)).collect(),
            stage_p50_ms: 0.0,
            stage_p99_ms: 0.0,
        }
    }

    /// Skips reported by publishers land on the subscriber's row; a gone subscriber keeps one.
    #[test]
    fn the_topic_table_shows_each_subscribers_skips() {
        let docs = [
            stats("ingest", &[], &[("video/context", "scorer", 3), ("sensor/emg", "encoder-emg", 2)]),
            stats("fusion", &["video/context"], &[]),
            stats("scorer", &["video/context"], &[]),
        ];
        let table = render_topics(docs.iter());
        let row = |sub: &str, topic: &str| {
            table
                .lines()
                .find(|l| l.starts_with(topic) && l.split_whitespace().nth(1) == Some(sub))
                .unwrap_or_else(|| panic!("no row for {sub} on {topic}:\n{table}"))
                .split_whitespace()
                .last()
                .unwrap()
                .to_string()
        };
        assert_eq!(row("scorer", "video/context"), "3");
        assert_eq!(row("fusion", "video/context"), "0");
        assert_eq!(row("encoder-emg", "sensor/emg"), "2");
        assert_eq!(table.lines().count(), 4, "{table}");
    }
}
