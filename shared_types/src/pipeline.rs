//! `pipeline.toml`: the process set `mmsim up` starts, and its validation.
//!
//! Parsing and every check that needs only the text live here; checks against the file system
//! (binaries, model files, data) are made by the supervisor with [`locate`] for the line numbers.
//! Every problem is reported with its key path, its line and what was expected, and all problems
//! of a file are reported at once.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::ops::Range;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::modality::Modality;
use crate::topic;

/// The `[run]` table: settings shared by every service of a run.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Clip dataset (HDF5 written by `mmsim prepare` or `mmsim synth`).
    pub data: Option<PathBuf>,
    /// Checkpoint directory written by `mmsim train`.
    pub checkpoint: Option<PathBuf>,
    /// Which split of the dataset ingest streams: `train`, `val`, `test` or `all`.
    #[serde(default = "default_split")]
    pub split: String,
    /// Seed of every random choice the run makes (diffusion noise included).
    #[serde(default)]
    pub seed: u64,
    /// How long fusion waits for a clip's features before it fuses what has arrived.
    #[serde(default = "default_deadline_ms")]
    pub deadline_ms: u64,
    /// How long a publisher waits for a subscriber whose buffer stays full before it skips it.
    #[serde(default = "default_stall_timeout_ms")]
    pub stall_timeout_ms: u64,
    /// Each rung of the stop ladder (stop event, SIGTERM, SIGKILL) waits at most this long.
    #[serde(default = "default_stop_timeout_ms")]
    pub stop_timeout_ms: u64,
    /// A service that publishes no statistics and uses no CPU time for this long is hung (a
    /// stopped or deadlocked process): the supervisor kills it and its restart policy applies.
    /// 0 turns the watchdog off.
    #[serde(default = "default_hang_timeout_ms")]
    pub hang_timeout_ms: u64,
    /// Stream at most this many clips, then end the run.
    pub clips: Option<u64>,
    /// Directory for the run's report (metric table, frame strips, drift plot).
    pub report: Option<PathBuf>,
}

fn default_split() -> String {
    "test".into()
}
fn default_deadline_ms() -> u64 {
    2000
}
fn default_stall_timeout_ms() -> u64 {
    10_000
}
fn default_stop_timeout_ms() -> u64 {
    2000
}
fn default_hang_timeout_ms() -> u64 {
    30_000
}

/// One `[[service]]` table.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceSection {
    pub name: String,
    pub kind: String,
    #[serde(default = "default_true")]
    pub enabled: bool,
    #[serde(default)]
    pub inputs: Vec<String>,
    #[serde(default)]
    pub outputs: Vec<String>,
    #[serde(default = "default_restart")]
    pub restart: String,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Scheduling niceness of the process, 0 to 19. A compute-heavy service set above the
    /// others yields the CPU at once to the light ones that hand clips on.
    #[serde(default)]
    pub nice: i32,
    /// Executable to start instead of the running `mmsim` (for example a CUDA build).
    pub binary: Option<PathBuf>,
    /// Encoder: the modality it serves.
    pub modality: Option<String>,
    /// Model services: a checkpoint directory other than `[run].checkpoint`.
    pub checkpoint: Option<PathBuf>,
    /// Model services: `cpu`, `cuda` or `cuda:N`.
    pub device: Option<String>,
    /// Sampler: `ddpm`, `ddim` or `dpm++2m`.
    pub sampler: Option<String>,
    /// Sampler: denoising steps.
    pub steps: Option<u32>,
    /// Sampler: DDIM stochasticity in [0, 1].
    pub eta: Option<f64>,
    /// Sampler on CUDA: sample each clip as one CUDA graph, captured at start-up, which a
    /// deterministic sampler only (DPM-Solver++, or DDIM with η = 0) can replay.
    pub cuda_graph: Option<bool>,
    /// Ingest: `fast`, `realtime`, or a multiple of the recording's rate.
    pub rate: Option<toml::Value>,
    /// Pattern source: the shapes it sends, one per message in turn.
    pub shapes: Option<Vec<Vec<usize>>>,
    /// Pattern source: the element type of each output, paired with `outputs`.
    pub dtypes: Option<Vec<String>>,
    /// Pattern source: how many messages to send.
    pub count: Option<u64>,
    /// Pattern source: pause between messages. Ingest: one clip every this many milliseconds
    /// (overrides `rate`), so that latency is measured without queueing; the streams end one
    /// interval after the last clip.
    pub interval_ms: Option<u64>,
    /// Recorder: the MCAP file to write.
    pub output: Option<PathBuf>,
    /// Ingest: stream the split this many times, each pass started by the robustness driver.
    pub passes: Option<u32>,
    /// Ingest: publish a recorded MCAP file instead of the clip dataset (`mmsim replay`).
    pub replay: Option<PathBuf>,
    /// Scorer: the directory of `mmsim weights` (LPIPS and FVD networks); `"default"` is
    /// `$MMSIM_WEIGHTS` or `~/.local/share/mmsim/weights`. Unset: no perceptual metrics.
    pub weights: Option<PathBuf>,
}

fn default_true() -> bool {
    true
}
fn default_restart() -> String {
    "on-failure".into()
}
fn default_max_restarts() -> u32 {
    5
}
fn default_backoff_ms() -> u64 {
    200
}

/// The whole file, as written.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineFile {
    pub run: RunSection,
    #[serde(rename = "service", default)]
    pub services: Vec<ServiceSection>,
}

/// What a service process does; `mmsim service <kind>` runs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ServiceKind {
    Ingest,
    Encoder,
    Fusion,
    Sampler,
    Scorer,
    Recorder,
    /// Diagnostics: publishes tensors of known content.
    PatternSource,
    /// Diagnostics: forwards every message of its input to its output.
    Relay,
    /// Diagnostics: checks the content of what a pattern source sent.
    PatternSink,
}

impl ServiceKind {
    pub const ALL: [ServiceKind; 9] = [
        ServiceKind::Ingest,
        ServiceKind::Encoder,
        ServiceKind::Fusion,
        ServiceKind::Sampler,
        ServiceKind::Scorer,
        ServiceKind::Recorder,
        ServiceKind::PatternSource,
        ServiceKind::Relay,
        ServiceKind::PatternSink,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ServiceKind::Ingest => "ingest",
            ServiceKind::Encoder => "encoder",
            ServiceKind::Fusion => "fusion",
            ServiceKind::Sampler => "sampler",
            ServiceKind::Scorer => "scorer",
            ServiceKind::Recorder => "recorder",
            ServiceKind::PatternSource => "pattern-source",
            ServiceKind::Relay => "relay",
            ServiceKind::PatternSink => "pattern-sink",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// Whether the kind loads part of a checkpoint.
    pub fn needs_checkpoint(self) -> bool {
        matches!(self, ServiceKind::Encoder | ServiceKind::Fusion | ServiceKind::Sampler)
    }

    /// (fewest, most) inputs and outputs the kind takes; `None` = no upper bound.
    fn port_counts(self) -> ((usize, Option<usize>), (usize, Option<usize>)) {
        match self {
            ServiceKind::Ingest => ((0, Some(0)), (1, None)),
            ServiceKind::Encoder => ((1, Some(1)), (1, Some(1))),
            // `video/context` alone is the no-action baseline: every modality masked.
            ServiceKind::Fusion => ((1, None), (1, Some(1))),
            ServiceKind::Sampler => ((2, Some(2)), (1, Some(1))),
            ServiceKind::Scorer => ((2, Some(3)), (1, Some(1))),
            ServiceKind::Recorder => ((1, None), (0, Some(0))),
            ServiceKind::PatternSource => ((0, Some(0)), (1, None)),
            ServiceKind::Relay => ((1, None), (1, None)),
            ServiceKind::PatternSink => ((1, None), (0, Some(0))),
        }
    }
}

impl fmt::Display for ServiceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What the supervisor does when a service exits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Leave it stopped; the others keep running.
    Never,
    /// Restart it when it exits with an error or is killed by a signal.
    OnFailure,
    /// Restart it whenever it exits, unless the run is stopping.
    Always,
}

impl RestartPolicy {
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "never" => Some(Self::Never),
            "on-failure" => Some(Self::OnFailure),
            "always" => Some(Self::Always),
            _ => None,
        }
    }
}

/// How fast ingest streams clips.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rate {
    /// As fast as the subscribers take them.
    Fast,
    /// At the recording's rate times this factor (1.0 = real time).
    Multiple(f64),
}

/// The diffusion sampler a sampler service runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SamplerKind {
    #[serde(rename = "ddpm")]
    Ddpm,
    #[serde(rename = "ddim")]
    Ddim,
    #[serde(rename = "dpm++2m")]
    DpmSolver2M,
}

impl SamplerKind {
    pub const ALL: [SamplerKind; 3] = [SamplerKind::Ddpm, SamplerKind::Ddim, SamplerKind::DpmSolver2M];

    pub fn name(self) -> &'static str {
        match self {
            SamplerKind::Ddpm => "ddpm",
            SamplerKind::Ddim => "ddim",
            SamplerKind::DpmSolver2M => "dpm++2m",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }
}

/// A service after validation: every string resolved to its type.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ServiceConfig {
    pub name: String,
    pub kind: ServiceKind,
    pub enabled: bool,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub restart: RestartPolicy,
    pub max_restarts: u32,
    pub backoff_ms: u64,
    pub nice: i32,
    pub binary: Option<PathBuf>,
    pub modality: Option<Modality>,
    pub checkpoint: Option<PathBuf>,
    pub device: String,
    pub sampler: SamplerKind,
    pub steps: u32,
    pub eta: f64,
    pub cuda_graph: bool,
    pub rate: Rate,
    pub shapes: Vec<Vec<usize>>,
    pub dtypes: Vec<crate::DType>,
    pub count: u64,
    pub interval_ms: u64,
    pub output: Option<PathBuf>,
    pub passes: u32,
    pub weights: Option<PathBuf>,
    pub replay: Option<PathBuf>,
    /// Index of the `[[service]]` table in the file, for error locations.
    pub index: usize,
}

impl ServiceConfig {
    /// Whether this service subscribes to `topic`.
    pub fn subscribes(&self, topic: &str) -> bool {
        self.inputs.iter().any(|i| i == topic || i == topic::WILDCARD)
    }
}

/// A validated `pipeline.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Pipeline {
    pub run: RunSection,
    pub services: Vec<ServiceConfig>,
}

impl Pipeline {
    pub fn service(&self, name: &str) -> Option<&ServiceConfig> {
        self.services.iter().find(|s| s.name == name)
    }

    pub fn enabled(&self) -> impl Iterator<Item = &ServiceConfig> {
        self.services.iter().filter(|s| s.enabled)
    }

    /// Every topic some enabled service publishes, with its publisher.
    pub fn published_topics(&self) -> BTreeMap<String, String> {
        let mut map = BTreeMap::new();
        for s in self.enabled() {
            for o in &s.outputs {
                map.entry(o.clone()).or_insert_with(|| s.name.clone());
            }
        }
        map
    }
}

/// One problem found in a `pipeline.toml`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// Key path, e.g. `service[2].inputs[1]`.
    pub path: String,
    /// 1-based line of the key, when known.
    pub line: Option<usize>,
    pub message: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(line) => write!(f, "line {line}: `{}`: {}", self.path, self.message),
            None => write!(f, "`{}`: {}", self.path, self.message),
        }
    }
}

/// Every problem of one file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct PipelineError {
    pub file: String,
    pub problems: Vec<Problem>,
}

impl fmt::Display for PipelineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.problems.len();
        write!(f, "`{}` is not a valid pipeline ({n} problem{})", self.file, if n == 1 { "" } else { "s" })?;
        for p in &self.problems {
            write!(f, "\n  {}:{p}", self.file)?;
        }
        Ok(())
    }
}

/// One step of a key path.
#[derive(Debug, Clone, Copy)]
pub enum Seg<'a> {
    Key(&'a str),
    Index(usize),
}

/// Byte span of the value at `path` in the TOML `text` (the key itself for a table entry).
pub fn locate(text: &str, path: &[Seg]) -> Option<Range<usize>> {
    let root = toml::de::DeTable::parse(text).ok()?;
    let mut span = root.span();
    let mut value: Option<&toml::de::DeValue> = None;
    let mut table = Some(root.get_ref());
    for (i, seg) in path.iter().enumerate() {
        match *seg {
            Seg::Key(k) => {
                let t = match (table, value) {
                    (Some(t), _) => t,
                    (None, Some(toml::de::DeValue::Table(t))) => t,
                    _ => return Some(span),
                };
                let (key, v) = t.get_key_value(k)?;
                // For the last segment point at the key, where a reader looks first.
                span = if i + 1 == path.len() { key.span() } else { v.span() };
                value = Some(v.get_ref());
                table = None;
            }
            Seg::Index(idx) => match value {
                Some(toml::de::DeValue::Array(a)) => {
                    let v = a.get(idx)?;
                    span = v.span();
                    value = Some(v.get_ref());
                    table = None;
                }
                _ => return Some(span),
            },
        }
    }
    Some(span)
}

/// 1-based line of byte `offset` in `text`.
pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].bytes().filter(|&b| b == b'\n').count() + 1
}

/// Collects problems and resolves their lines against the file's text.
pub struct Problems<'t> {
    text: &'t str,
    list: Vec<Problem>,
}

impl<'t> Problems<'t> {
    pub fn new(text: &'t str) -> Self {
        Self { text, list: Vec::new() }
    }

    pub fn push(&mut self, path: &[Seg], message: impl Into<String>) {
        let line = locate(self.text, path).map(|r| line_of(self.text, r.start));
        self.list.push(Problem { path: render_path(path), line, message: message.into() });
    }

    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    pub fn into_result<T>(self, file: &str, ok: T) -> Result<T, PipelineError> {
        if self.list.is_empty() {
            Ok(ok)
        } else {
            Err(PipelineError { file: file.to_string(), problems: self.list })
        }
    }
}

fn render_path(path: &[Seg]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) => {
                if !s.is_empty() {
                    s.push('.');
                }
                s.push_str(k);
            }
            Seg::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

/// Parses and validates the text of a `pipeline.toml`; `file` names it in messages.
pub fn parse(file: &str, text: &str) -> Result<Pipeline, PipelineError> {
    let raw: PipelineFile = toml::from_str(text).map_err(|e| {
        // An empty span is the whole document's: a missing top-level key.
        let at = e.span().filter(|r| !r.is_empty()).map(|r| r.start);
        PipelineError {
            file: file.to_string(),
            problems: vec![Problem {
                path: error_path(text, at, e.message()),
                line: at.map(|a| line_of(text, a)),
                message: e.message().trim().to_string(),
            }],
        }
    })?;
    let mut problems = Problems::new(text);
    let pipeline = check(&raw, &mut problems);
    problems.into_result(file, pipeline)
}

/// The key path of a deserialization error: the entry holding byte `at` of the text (a value of
/// the wrong type, an unknown key), plus the key a "missing field" message `msg` names;
/// `(syntax)` when the text does not parse as TOML at all.
fn error_path(text: &str, at: Option<usize>, msg: &str) -> String {
    let mut path = at.and_then(|a| path_at(text, a)).unwrap_or_default();
    let named = msg.split('`').nth(1).filter(|_| msg.starts_with("missing field"));
    if let Some(key) = named {
        if !path.is_empty() {
            path.push('.');
        }
        path.push_str(key);
    }
    if path.is_empty() { "(syntax)".to_string() } else { path }
}

/// The key path (`service[1].backoff_ms`) of the innermost entry whose key or value holds byte
/// `offset` of the TOML `text`: the inverse of [`locate`]. (A table's own span is its header
/// only, so every table is searched.)
fn path_at(text: &str, offset: usize) -> Option<String> {
    use toml::de::{DeTable, DeValue};
    fn join(head: String, rest: String) -> String {
        match rest.chars().next() {
            None => head,
            Some('[') => head + &rest,
            Some(_) => head + "." + &rest,
        }
    }
    fn in_value(v: &toml::Spanned<DeValue>, offset: usize) -> Option<String> {
        match v.get_ref() {
            DeValue::Table(t) => in_table(t, offset),
            DeValue::Array(a) => a.iter().enumerate().find_map(|(i, e)| {
                let here = e.span().contains(&offset).then(String::new);
                in_value(e, offset).or(here).map(|rest| join(format!("[{i}]"), rest))
            }),
            _ => None,
        }
    }
    fn in_table(t: &DeTable, offset: usize) -> Option<String> {
        t.iter().find_map(|(k, v)| {
            let here = (k.span().contains(&offset) || v.span().contains(&offset)).then(String::new);
            in_value(v, offset).or(here).map(|rest| join(k.get_ref().to_string(), rest))
        })
    }
    in_table(DeTable::parse(text).ok()?.get_ref(), offset)
}

fn range_check<T: PartialOrd + fmt::Display + Copy>(
    problems: &mut Problems,
    path: &[Seg],
    value: T,
    lo: T,
    hi: T,
) {
    if value < lo || value > hi {
        problems.push(path, format!("{value} is out of range; expected {lo} to {hi}"));
    }
}

fn check(raw: &PipelineFile, p: &mut Problems) -> Pipeline {
    use Seg::{Index, Key};
    let run = &raw.run;
    range_check(p, &[Key("run"), Key("deadline_ms")], run.deadline_ms, 1, 600_000);
    range_check(p, &[Key("run"), Key("stall_timeout_ms")], run.stall_timeout_ms, 10, 3_600_000);
    range_check(p, &[Key("run"), Key("stop_timeout_ms")], run.stop_timeout_ms, 10, 600_000);
    // A publisher waiting out a stall timeout publishes no statistics meanwhile.
    if run.hang_timeout_ms != 0 && run.hang_timeout_ms <= run.stall_timeout_ms {
        p.push(
            &[Key("run"), Key("hang_timeout_ms")],
            format!(
                "{} is not above `stall_timeout_ms` ({}): a service waiting out a stall would be killed as hung; expected more, or 0 for no watchdog",
                run.hang_timeout_ms, run.stall_timeout_ms
            ),
        );
    }
    if let Some(c) = run.clips {
        range_check(p, &[Key("run"), Key("clips")], c, 1, u64::MAX);
    }
    if !["train", "val", "test", "all"].contains(&run.split.as_str()) {
        p.push(
            &[Key("run"), Key("split")],
            format!("unknown split `{}`; expected train, val, test or all", run.split),
        );
    }
    if raw.services.is_empty() {
        p.push(&[Key("service")], "no `[[service]]` is declared; expected at least one");
    }

    let mut seen: BTreeMap<&str, usize> = BTreeMap::new();
    let mut services = Vec::new();
    for (i, s) in raw.services.iter().enumerate() {
        let at = |k: &'static str| [Key("service"), Index(i), Key(k)];
        if let Some(first) = seen.insert(s.name.as_str(), i) {
            p.push(
                &at("name"),
                format!("duplicate service name `{}` (first declared by service[{first}]); expected names to be unique", s.name),
            );
        }
        if !is_valid_service_name(&s.name) {
            p.push(
                &at("name"),
                format!("`{}` is not a valid service name; expected letters, digits, `-` and `_`", s.name),
            );
        }
        let kind = ServiceKind::from_name(&s.kind);
        if kind.is_none() {
            let names: Vec<_> = ServiceKind::ALL.iter().map(|k| k.name()).collect();
            p.push(&at("kind"), format!("unknown kind `{}`; expected one of {}", s.kind, names.join(", ")));
        }
        let restart = RestartPolicy::from_name(&s.restart);
        if restart.is_none() {
            p.push(
                &at("restart"),
                format!("unknown restart policy `{}`; expected never, on-failure or always", s.restart),
            );
        }
        range_check(p, &at("max_restarts"), s.max_restarts, 0, 1000);
        range_check(p, &at("backoff_ms"), s.backoff_ms, 1, 600_000);
        range_check(p, &at("nice"), s.nice, 0, 19);

        for (j, t) in s.inputs.iter().chain(&s.outputs).enumerate() {
            let (key, idx) = if j < s.inputs.len() { ("inputs", j) } else { ("outputs", j - s.inputs.len()) };
            let ok = topic::is_valid_name(t) || (key == "inputs" && t == topic::WILDCARD);
            if !ok {
                p.push(
                    &[Key("service"), Index(i), Key(key), Index(idx)],
                    format!("`{t}` is not a valid topic name; expected lowercase segments separated by `/`"),
                );
            }
        }
        if let Some(kind) = kind {
            let ((in_lo, in_hi), (out_lo, out_hi)) = kind.port_counts();
            let wildcard = s.inputs.iter().any(|t| t == topic::WILDCARD);
            if !wildcard && (s.inputs.len() < in_lo || in_hi.is_some_and(|h| s.inputs.len() > h)) {
                p.push(
                    &at("inputs"),
                    format!("a {kind} takes {} inputs, found {}", count_range(in_lo, in_hi), s.inputs.len()),
                );
            }
            if s.outputs.len() < out_lo || out_hi.is_some_and(|h| s.outputs.len() > h) {
                p.push(
                    &at("outputs"),
                    format!(
                        "a {kind} takes {} outputs, found {}",
                        count_range(out_lo, out_hi),
                        s.outputs.len()
                    ),
                );
            }
        }

        let modality = match &s.modality {
            Some(m) => match m.parse::<Modality>() {
                Ok(m) => Some(m),
                Err(e) => {
                    p.push(&at("modality"), e.to_string());
                    None
                }
            },
            None => None,
        };
        if kind == Some(ServiceKind::Encoder) && s.modality.is_none() {
            p.push(&at("kind"), "an encoder needs `modality`; expected one of hand_pose, hand_force, body_pose, emg, gaze, text");
        }
        if let (Some(ServiceKind::Encoder), Some(m)) = (kind, modality) {
            let (want_in, want_out) = (topic::sensor(m), topic::feature(m));
            if s.inputs.first().is_some_and(|t| *t != want_in) {
                p.push(
                    &[Key("service"), Index(i), Key("inputs"), Index(0)],
                    format!("the {m} encoder reads `{want_in}`, found `{}`", s.inputs[0]),
                );
            }
            if s.outputs.first().is_some_and(|t| *t != want_out) {
                p.push(
                    &[Key("service"), Index(i), Key("outputs"), Index(0)],
                    format!("the {m} encoder writes `{want_out}`, found `{}`", s.outputs[0]),
                );
            }
        }

        let device = s.device.clone().unwrap_or_else(|| "cpu".into());
        if !is_valid_device(&device) {
            p.push(&at("device"), format!("unknown device `{device}`; expected cpu, cuda or cuda:N"));
        }
        let sampler = match &s.sampler {
            Some(name) => SamplerKind::from_name(name).unwrap_or_else(|| {
                p.push(&at("sampler"), format!("unknown sampler `{name}`; expected ddpm, ddim or dpm++2m"));
                SamplerKind::DpmSolver2M
            }),
            None => SamplerKind::DpmSolver2M,
        };
        let steps = s.steps.unwrap_or(20);
        range_check(p, &at("steps"), steps, 1, 1000);
        let eta = s.eta.unwrap_or(0.0);
        if !(0.0..=1.0).contains(&eta) {
            p.push(&at("eta"), format!("{eta} is out of range; expected 0 to 1"));
        }
        let cuda_graph = s.cuda_graph.unwrap_or(false);
        if cuda_graph {
            if kind != Some(ServiceKind::Sampler) {
                p.push(&at("cuda_graph"), "only a sampler samples clips as CUDA graphs");
            } else if !device.starts_with("cuda") {
                p.push(&at("cuda_graph"), format!("CUDA graphs need a CUDA device; `device` is `{device}`"));
            } else if sampler == SamplerKind::Ddpm || eta > 0.0 {
                p.push(
                    &at("cuda_graph"),
                    "a CUDA graph replays the noise drawn when it was captured; expected a deterministic sampler (dpm++2m, or ddim with eta = 0)",
                );
            }
        }
        let rate = match &s.rate {
            None => Rate::Fast,
            Some(toml::Value::String(v)) if v == "fast" => Rate::Fast,
            Some(toml::Value::String(v)) if v == "realtime" => Rate::Multiple(1.0),
            Some(toml::Value::Float(f)) if *f > 0.0 && f.is_finite() => Rate::Multiple(*f),
            Some(toml::Value::Integer(n)) if *n > 0 => Rate::Multiple(*n as f64),
            Some(other) => {
                p.push(
                    &at("rate"),
                    format!("{other} is not a rate; expected \"fast\", \"realtime\" or a positive multiple"),
                );
                Rate::Fast
            }
        };
        let dtypes: Vec<_> = s
            .dtypes
            .iter()
            .flatten()
            .enumerate()
            .filter_map(|(j, d)| {
                let parsed = crate::DType::from_name(d);
                if parsed.is_none() {
                    p.push(
                        &[Key("service"), Index(i), Key("dtypes"), Index(j)],
                        format!("unknown dtype `{d}`; expected u8, i32 or f32"),
                    );
                }
                parsed
            })
            .collect();
        let shapes = s.shapes.clone().unwrap_or_default();
        if kind == Some(ServiceKind::Relay) && s.inputs.len() != s.outputs.len() {
            p.push(
                &at("outputs"),
                format!(
                    "a relay forwards input i to output i: {} inputs but {} outputs",
                    s.inputs.len(),
                    s.outputs.len()
                ),
            );
        }
        if kind == Some(ServiceKind::PatternSource) {
            if shapes.is_empty() {
                p.push(
                    &at("kind"),
                    "a pattern-source needs `shapes`; expected a list of shapes such as [[4], [2, 3]]",
                );
            }
            if s.dtypes.as_ref().is_some_and(|d| d.len() != s.outputs.len()) {
                p.push(
                    &at("dtypes"),
                    format!(
                        "{} dtypes for {} outputs; expected one dtype per output",
                        dtypes.len(),
                        s.outputs.len()
                    ),
                );
            }
            for (j, shape) in shapes.iter().enumerate() {
                if shape.is_empty() || shape.len() > crate::MAX_RANK || shape.contains(&0) {
                    p.push(
                        &[Key("service"), Index(i), Key("shapes"), Index(j)],
                        format!(
                            "shape {shape:?} is invalid; expected 1 to {} positive dimensions",
                            crate::MAX_RANK
                        ),
                    );
                }
            }
        }
        let count = s.count.unwrap_or(100);
        range_check(p, &at("count"), count, 1, 100_000_000);
        if let Some(n) = s.passes {
            range_check(p, &at("passes"), n, 1, 1000);
        }
        let interval_ms = s.interval_ms.unwrap_or(0);
        range_check(p, &at("interval_ms"), interval_ms, 0, 3_600_000);

        services.push(ServiceConfig {
            name: s.name.clone(),
            kind: kind.unwrap_or(ServiceKind::Relay),
            enabled: s.enabled,
            inputs: s.inputs.clone(),
            outputs: s.outputs.clone(),
            restart: restart.unwrap_or(RestartPolicy::OnFailure),
            max_restarts: s.max_restarts,
            backoff_ms: s.backoff_ms,
            nice: s.nice,
            binary: s.binary.clone(),
            modality,
            checkpoint: s.checkpoint.clone(),
            device,
            sampler,
            steps,
            eta,
            cuda_graph,
            rate,
            shapes,
            dtypes: if s.dtypes.is_some() { dtypes } else { vec![crate::DType::F32; s.outputs.len()] },
            count,
            interval_ms,
            output: s.output.clone(),
            passes: s.passes.unwrap_or(1),
            replay: s.replay.clone(),
            weights: s.weights.clone(),
            index: i,
        });
    }

    // Topics: one publisher each, and every subscription served by an enabled publisher.
    let mut publisher_of: BTreeMap<&str, (usize, &str)> = BTreeMap::new();
    for (i, s) in raw.services.iter().enumerate().filter(|(_, s)| s.enabled) {
        for (j, t) in s.outputs.iter().enumerate() {
            if let Some((_, other)) = publisher_of.insert(t, (i, &s.name)) {
                p.push(
                    &[Key("service"), Index(i), Key("outputs"), Index(j)],
                    format!(
                        "topic `{t}` is already published by `{other}`; expected one publisher per topic"
                    ),
                );
            }
        }
    }
    let published: BTreeSet<&str> = publisher_of.keys().copied().collect();
    for (i, s) in raw.services.iter().enumerate().filter(|(_, s)| s.enabled) {
        for (j, t) in s.inputs.iter().enumerate() {
            if t != topic::WILDCARD && !published.contains(t.as_str()) && topic::is_valid_name(t) {
                let known: Vec<_> = published.iter().copied().collect();
                p.push(
                    &[Key("service"), Index(i), Key("inputs"), Index(j)],
                    format!(
                        "no enabled service publishes `{t}`; expected one of: {}",
                        if known.is_empty() { "(none)".to_string() } else { known.join(", ") }
                    ),
                );
            }
        }
    }

    Pipeline { run: raw.run.clone(), services }
}

fn count_range(lo: usize, hi: Option<usize>) -> String {
    match hi {
        Some(h) if h == lo => format!("exactly {lo}"),
        Some(h) => format!("{lo} to {h}"),
        None => format!("at least {lo}"),
    }
}

fn is_valid_service_name(s: &str) -> bool {
    !s.is_empty() && s.len() <= 64 && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

fn is_valid_device(d: &str) -> bool {
    d == "cpu" || d == "cuda" || d.strip_prefix("cuda:").is_some_and(|n| n.parse::<usize>().is_ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[run]
seed = 3

[[service]]
name = "source"
kind = "pattern-source"
outputs = ["test/a", "test/b"]
shapes = [[4], [2, 3]]
dtypes = ["f32", "u8"]

[[service]]
name = "sink"
kind = "pattern-sink"
inputs = ["test/a"]
restart = "never"
"#;

    fn problems(text: &str) -> Vec<Problem> {
        parse("p.toml", text).unwrap_err().problems
    }

    #[test]
    fn a_good_file_parses() {
        let p = parse("p.toml", GOOD).unwrap();
        assert_eq!(p.services.len(), 2);
        assert_eq!(p.services[0].dtypes, vec![crate::DType::F32, crate::DType::U8]);
        assert_eq!(p.services[1].restart, RestartPolicy::Never);
        assert_eq!(p.run.deadline_ms, 2000);
    }

    #[test]
    fn an_unknown_key_names_key_and_line() {
        let text = GOOD.replace("restart = \"never\"", "restrat = \"never\"");
        let ps = problems(&text);
        assert_eq!(ps.len(), 1);
        assert_eq!(ps[0].path, "service[1].restrat");
        assert_eq!(ps[0].line, Some(16));
        assert!(ps[0].message.contains("unknown field"), "{}", ps[0].message);
    }

    #[test]
    fn a_value_of_the_wrong_type_names_its_key() {
        let ps = problems(&GOOD.replace("seed = 3", "deadline_ms = \"2s\""));
        assert_eq!((ps[0].path.as_str(), ps[0].line), ("run.deadline_ms", Some(3)));
        assert!(ps[0].message.contains("expected u64"), "{}", ps[0].message);
        let ps = problems(&GOOD.replace("shapes = [[4], [2, 3]]", "shapes = [[4], [2, -3]]"));
        assert_eq!(ps[0].path, "service[0].shapes[1][1]");
        let ps = problems(&GOOD.replace("name = \"sink\"\n", ""));
        assert_eq!(ps[0].path, "service[1].name", "{}", ps[0].message);
        assert_eq!(problems("[run\n")[0].path, "(syntax)");
        // A missing top-level table is the document's, not its first entry's.
        let ps = problems("[[service]]\nname = \"a\"\nkind = \"relay\"\n");
        assert_eq!((ps[0].path.as_str(), ps[0].line), ("run", None), "{}", ps[0].message);
    }

    #[test]
    fn cuda_graphs_need_a_cuda_sampler_that_draws_no_noise_of_its_own() {
        let sampler = |keys: &str| {
            format!(
                "{GOOD}\n[[service]]\nname = \"sampler\"\nkind = \"sampler\"\ninputs = [\"test/a\", \"test/b\"]\noutputs = [\"video/predicted\"]\n{keys}\n"
            )
        };
        let ok = parse("p.toml", &sampler("device = \"cuda\"\ncuda_graph = true")).unwrap();
        assert!(ok.services[2].cuda_graph);
        let cases = [
            ("cuda_graph = true", "need a CUDA device"),
            ("device = \"cuda:1\"\ncuda_graph = true\nsampler = \"ddpm\"", "deterministic sampler"),
            ("device = \"cuda\"\ncuda_graph = true\nsampler = \"ddim\"\neta = 0.5", "deterministic sampler"),
        ];
        for (keys, want) in cases {
            let ps = problems(&sampler(keys));
            assert_eq!(ps[0].path, "service[2].cuda_graph", "{keys}: {ps:?}");
            assert!(ps[0].message.contains(want), "{keys}: {}", ps[0].message);
        }
        let ps = problems(&GOOD.replace("restart = \"never\"", "restart = \"never\"\ncuda_graph = true"));
        assert!(ps[0].message.contains("only a sampler"), "{}", ps[0].message);
    }

    #[test]
    fn a_duplicate_name_points_at_the_second() {
        let text = GOOD.replace("name = \"sink\"", "name = \"source\"");
        let ps = problems(&text);
        assert_eq!(ps[0].path, "service[1].name");
        assert_eq!(ps[0].line, Some(13));
        assert!(ps[0].message.contains("duplicate service name `source`"));
    }

    #[test]
    fn an_unpublished_input_is_rejected() {
        let text = GOOD.replace("inputs = [\"test/a\"]", "inputs = [\"test/c\"]");
        let ps = problems(&text);
        assert_eq!(ps[0].path, "service[1].inputs[0]");
        assert_eq!(ps[0].line, Some(15));
        assert!(
            ps[0].message.contains("no enabled service publishes `test/c`; expected one of: test/a, test/b")
        );
    }

    #[test]
    fn out_of_range_values_are_rejected() {
        let text = GOOD.replace("seed = 3", "seed = 3\ndeadline_ms = 0");
        let ps = problems(&text);
        assert_eq!(ps[0].path, "run.deadline_ms");
        assert_eq!(ps[0].line, Some(4));
        assert!(ps[0].message.contains("0 is out of range; expected 1 to 600000"));
    }

    #[test]
    fn a_watchdog_shorter_than_a_stall_is_rejected() {
        let ps = problems(&GOOD.replace("seed = 3", "seed = 3\nhang_timeout_ms = 5000"));
        assert_eq!(ps[0].path, "run.hang_timeout_ms");
        assert!(ps[0].message.contains("5000 is not above `stall_timeout_ms` (10000)"), "{}", ps[0].message);
        let off = GOOD.replace("seed = 3", "seed = 3\nhang_timeout_ms = 0");
        assert_eq!(parse("p.toml", &off).unwrap().run.hang_timeout_ms, 0);
    }

    #[test]
    fn the_error_lists_every_problem_with_the_file() {
        let text = GOOD
            .replace("kind = \"pattern-sink\"", "kind = \"sinkk\"")
            .replace("seed = 3", "split = \"dev\"");
        let err = parse("p.toml", &text).unwrap_err();
        let shown = err.to_string();
        assert!(shown.starts_with("`p.toml` is not a valid pipeline (2 problems)"), "{shown}");
        assert!(shown.contains("p.toml:line 3: `run.split`: unknown split `dev`"), "{shown}");
        assert!(shown.contains("`service[1].kind`: unknown kind `sinkk`"), "{shown}");
    }
}
