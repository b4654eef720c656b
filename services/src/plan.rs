//! The topic plan: every topic of a run with its element type, worst-case payload size and
//! port counts, derived from `pipeline.toml` before anything starts.
//!
//! Publishers are created with exactly the planned payload size and a static allocation
//! strategy, so no sample is ever lost to a reallocation; every topic keeps room for one more
//! publisher and two more subscribers than declared, so a service swapped in make-before-break
//! and an observer such as `mmsim top` always find a free port (the supervisor refuses a second
//! swap of a service until the first one's old process has ended).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use shared_types::pipeline::{Pipeline, ServiceKind};
use shared_types::topic::{self, TopicKind};
use shared_types::{DType, Modality};

use crate::transport::MAX_CONSUMERS;

/// Ports beyond the declared ones: a swapped-in twin and an observer.
pub const SPARE_PUBLISHERS: usize = 1;
pub const SPARE_SUBSCRIBERS: usize = 2;
/// Samples a subscriber may queue before its publisher waits.
pub const BUFFER: usize = 4;
/// Largest JSON document on the metrics and stats topics.
pub const MAX_JSON_BYTES: usize = 64 * 1024;

/// One topic of the plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopicSpec {
    pub name: String,
    pub dtype: DType,
    /// Worst-case payload length in elements.
    pub max_elements: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub buffer: usize,
    /// The services that subscribe to it, in declaration order; a subscriber's index here is
    /// its handshake slot.
    pub consumers: Vec<String>,
}

/// The supervisor's iceoryx2 node name, and its consumer name on the statistics topic.
pub const SUPERVISOR: &str = "supervisor";

impl TopicSpec {
    /// Shared memory the topic may take at most: every publisher's data segment holds a
    /// sample for each subscriber buffer slot and borrow, plus its own loans.
    pub fn worst_case_bytes(&self) -> u64 {
        let sample = (self.max_elements * self.dtype.size_bytes() + 256) as u64;
        let samples_per_publisher = (self.max_subscribers * (self.buffer + self.buffer.max(2)) + 2) as u64;
        sample * samples_per_publisher * self.max_publishers as u64
    }

    /// The handshake slot of `service`, if it is a planned consumer.
    pub fn slot_of(&self, service: &str) -> Option<usize> {
        self.consumers.iter().position(|c| c == service)
    }
}

/// Sizes of the model-facing tensors, read from the clip dataset and the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    /// Context frames per clip.
    pub history: usize,
    /// Predicted frames per clip.
    pub horizon: usize,
    pub height: usize,
    pub width: usize,
    /// Width of a modality feature and of a condition token.
    pub feature_dim: usize,
    /// Condition tokens per clip (history actions plus one per predicted frame).
    pub condition_tokens: usize,
}

impl Geometry {
    pub fn frames(&self) -> usize {
        self.history + self.horizon
    }

    fn frame_elements(&self) -> usize {
        3 * self.height * self.width
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error(
        "topic `{topic}` (published by `{service}`) needs the clip and model geometry; set `[run].data` and `[run].checkpoint`"
    )]
    NeedsGeometry { topic: String, service: String },
    #[error("topic `{topic}` has {n} subscribers; at most {MAX_CONSUMERS} are supported")]
    TooManyConsumers { topic: String, n: usize },
    #[error(
        "topic `{topic}` (published by `{service}`) needs the model's feature width; set `[run].checkpoint`"
    )]
    NeedsCheckpoint { topic: String, service: String },
    #[error("`{service}` publishes `{topic}`, which is not a {kind} output")]
    WrongOutput { service: String, topic: String, kind: &'static str },
}

/// All topics of a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TopicPlan {
    pub topics: BTreeMap<String, TopicSpec>,
}

impl TopicPlan {
    /// Derives the plan of `pipeline`; `geometry` is needed once a model topic is declared.
    pub fn derive(pipeline: &Pipeline, geometry: Option<&Geometry>) -> Result<Self, PlanError> {
        let mut plan = TopicPlan::default();
        let n_services = pipeline.enabled().count();
        // Declaration order is not topological; resolve relays until nothing changes.
        let mut pending: Vec<_> = pipeline.enabled().collect();
        while !pending.is_empty() {
            let before = pending.len();
            let mut rest = Vec::new();
            for s in pending {
                match output_shapes(s, geometry, &plan)? {
                    Some(outputs) => {
                        for (topic, dtype, max_elements) in outputs {
                            plan.topics.insert(
                                topic.clone(),
                                TopicSpec {
                                    name: topic,
                                    dtype,
                                    max_elements,
                                    max_publishers: 1 + SPARE_PUBLISHERS,
                                    max_subscribers: SPARE_SUBSCRIBERS,
                                    buffer: BUFFER,
                                    consumers: Vec::new(),
                                },
                            );
                        }
                    }
                    None => rest.push(s),
                }
            }
            if rest.len() == before {
                // Relays whose inputs nobody publishes: validation reports those already.
                break;
            }
            pending = rest;
        }
        plan.topics.insert(
            topic::STATS.to_string(),
            TopicSpec {
                name: topic::STATS.to_string(),
                dtype: DType::U8,
                max_elements: MAX_JSON_BYTES,
                max_publishers: n_services + 2 + SPARE_PUBLISHERS,
                // The recorder; the supervisor is its planned consumer, counted below.
                max_subscribers: 1 + SPARE_SUBSCRIBERS,
                buffer: 16,
                // The supervisor answers each service's handshake on it (`Context::ports`).
                consumers: vec![SUPERVISOR.to_string()],
            },
        );
        for s in pipeline.enabled() {
            for spec in plan.topics.values_mut() {
                if spec.name != topic::STATS && s.subscribes(&spec.name) {
                    spec.consumers.push(s.name.clone());
                }
            }
        }
        for spec in plan.topics.values_mut() {
            if spec.consumers.len() > MAX_CONSUMERS {
                return Err(PlanError::TooManyConsumers {
                    topic: spec.name.clone(),
                    n: spec.consumers.len(),
                });
            }
            spec.max_subscribers += spec.consumers.len();
        }
        Ok(plan)
    }

    pub fn get(&self, topic: &str) -> Option<&TopicSpec> {
        self.topics.get(topic)
    }

    pub fn worst_case_bytes(&self) -> u64 {
        self.topics.values().map(TopicSpec::worst_case_bytes).sum()
    }
}

/// A planned output: topic, dtype, most elements per message.
type OutputShape = (String, DType, usize);

/// The planned outputs of `s`; `None` while a relay's input is not planned yet.
fn output_shapes(
    s: &shared_types::pipeline::ServiceConfig,
    geometry: Option<&Geometry>,
    plan: &TopicPlan,
) -> Result<Option<Vec<OutputShape>>, PlanError> {
    let mut out = Vec::new();
    match s.kind {
        ServiceKind::PatternSource => {
            let max = s.shapes.iter().map(|sh| sh.iter().product()).max().unwrap_or(1);
            for (t, d) in s.outputs.iter().zip(&s.dtypes) {
                out.push((t.clone(), *d, max));
            }
        }
        ServiceKind::Relay => {
            for (i, o) in s.inputs.iter().zip(&s.outputs) {
                let Some(spec) = plan.get(i) else {
                    return Ok(None);
                };
                out.push((o.clone(), spec.dtype, spec.max_elements));
            }
        }
        _ => {
            for t in &s.outputs {
                let kind = TopicKind::of(t);
                if kind == TopicKind::Metrics {
                    out.push((t.clone(), DType::U8, MAX_JSON_BYTES));
                    continue;
                }
                let Some(g) = geometry else {
                    return Err(PlanError::NeedsGeometry { topic: t.clone(), service: s.name.clone() });
                };
                let wrong = || PlanError::WrongOutput {
                    service: s.name.clone(),
                    topic: t.clone(),
                    kind: s.kind.name(),
                };
                if matches!(kind, TopicKind::Feature(_) | TopicKind::Condition) && g.feature_dim == 0 {
                    return Err(PlanError::NeedsCheckpoint { topic: t.clone(), service: s.name.clone() });
                }
                let (dtype, n) = match (s.kind, kind) {
                    (ServiceKind::Ingest, TopicKind::Sensor(m)) => (DType::F32, g.frames() * m.frame_dim()),
                    (ServiceKind::Ingest, TopicKind::VideoContext) => {
                        (DType::U8, g.history * g.frame_elements())
                    }
                    (ServiceKind::Ingest, TopicKind::VideoTruth) => {
                        (DType::U8, g.horizon * g.frame_elements())
                    }
                    (ServiceKind::Encoder, TopicKind::Feature(_)) => (DType::F32, g.frames() * g.feature_dim),
                    (ServiceKind::Fusion, TopicKind::Condition) => {
                        (DType::F32, g.condition_tokens * g.feature_dim)
                    }
                    (ServiceKind::Sampler, TopicKind::VideoPredicted) => {
                        (DType::U8, g.horizon * g.frame_elements())
                    }
                    _ => return Err(wrong()),
                };
                out.push((t.clone(), dtype, n));
            }
        }
    }
    Ok(Some(out))
}

/// Every modality whose sensor topic is planned.
pub fn planned_modalities(plan: &TopicPlan) -> Vec<Modality> {
    Modality::ALL.into_iter().filter(|m| plan.get(&topic::sensor(*m)).is_some()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pipeline(text: &str) -> Pipeline {
        shared_types::pipeline::parse("t.toml", text).unwrap()
    }

    #[test]
    fn relay_outputs_follow_their_inputs_in_any_order() {
        let p = pipeline(
            r#"
[run]
[[service]]
name = "sink"
kind = "pattern-sink"
inputs = ["b/x"]
[[service]]
name = "relay"
kind = "relay"
inputs = ["a/x"]
outputs = ["b/x"]
[[service]]
name = "src"
kind = "pattern-source"
outputs = ["a/x"]
shapes = [[4], [64, 64, 3]]
dtypes = ["u8"]
"#,
        );
        let plan = TopicPlan::derive(&p, None).unwrap();
        let b = plan.get("b/x").unwrap();
        assert_eq!((b.dtype, b.max_elements), (DType::U8, 64 * 64 * 3));
        assert_eq!(b.consumers, vec!["sink".to_string()]);
        assert_eq!(b.max_subscribers, 1 + SPARE_SUBSCRIBERS);
        assert_eq!(plan.get("a/x").unwrap().consumers, vec!["relay".to_string()]);
    }

    #[test]
    fn model_topics_need_geometry() {
        let p = pipeline(
            r#"
[run]
[[service]]
name = "ingest"
kind = "ingest"
outputs = ["sensor/emg", "video/context"]
"#,
        );
        assert!(matches!(TopicPlan::derive(&p, None), Err(PlanError::NeedsGeometry { .. })));
        let g =
            Geometry { history: 4, horizon: 8, height: 64, width: 64, feature_dim: 32, condition_tokens: 12 };
        let plan = TopicPlan::derive(&p, Some(&g)).unwrap();
        assert_eq!(plan.get("sensor/emg").unwrap().max_elements, 12 * 16);
        assert_eq!(plan.get("video/context").unwrap().max_elements, 4 * 3 * 64 * 64);
    }
}
