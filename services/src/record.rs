//! The MCAP format of a run: one channel per topic with a schema.
//!
//! - Tensor topics carry `mmsim.Tensor` (protobuf): the header's fields and the raw
//!   little-endian payload, enough to publish the message again bit for bit.
//! - Video topics also get a `<topic>/image` channel of `foxglove.RawImage` (protobuf, `rgb8`),
//!   one message per frame, so Foxglove displays them.
//! - `metrics` and `control/stats` are JSON.
//!
//! The protobuf schemas are `FileDescriptorSet`s built here (no `protoc` needed).

use std::collections::BTreeMap;
use std::path::Path;

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};
use shared_types::header::N_STAGES;
use shared_types::{DType, MAX_RANK, TensorHeader};

pub const TENSOR_SCHEMA: &str = "mmsim.Tensor";
pub const IMAGE_SCHEMA: &str = "foxglove.RawImage";
/// Suffix of the display channels of video topics.
pub const IMAGE_SUFFIX: &str = "/image";

#[derive(Clone, PartialEq, Message)]
pub struct Timestamp {
    #[prost(int64, tag = "1")]
    pub seconds: i64,
    #[prost(int32, tag = "2")]
    pub nanos: i32,
}

#[derive(Clone, PartialEq, Message)]
pub struct RawImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    #[prost(string, tag = "4")]
    pub encoding: String,
    #[prost(fixed32, tag = "5")]
    pub step: u32,
    #[prost(bytes = "vec", tag = "6")]
    pub data: Vec<u8>,
    #[prost(string, tag = "7")]
    pub frame_id: String,
}

/// A tensor message with its header, as recorded.
#[derive(Clone, PartialEq, Message)]
pub struct Tensor {
    #[prost(uint32, tag = "1")]
    pub schema_version: u32,
    #[prost(string, tag = "2")]
    pub dtype: String,
    #[prost(uint32, tag = "3")]
    pub modality: u32,
    #[prost(uint32, repeated, tag = "4")]
    pub shape: Vec<u32>,
    #[prost(uint64, tag = "5")]
    pub clip_id: u64,
    #[prost(uint64, tag = "6")]
    pub sequence: u64,
    #[prost(uint32, tag = "7")]
    pub modality_mask: u32,
    #[prost(uint32, tag = "8")]
    pub flags: u32,
    #[prost(uint64, repeated, tag = "9")]
    pub started_ns: Vec<u64>,
    #[prost(uint64, repeated, tag = "10")]
    pub finished_ns: Vec<u64>,
    #[prost(uint64, tag = "11")]
    pub sent_ns: u64,
    /// The payload, little-endian elements of `dtype`.
    #[prost(bytes = "vec", tag = "12")]
    pub data: Vec<u8>,
}

impl Tensor {
    pub fn from_parts(h: &TensorHeader, data: Vec<u8>) -> Self {
        Self {
            schema_version: h.schema_version,
            dtype: h.dtype().map_or("?", DType::name).to_string(),
            modality: h.modality,
            shape: h.shape().iter().map(|&d| d as u32).collect(),
            clip_id: h.clip_id,
            sequence: h.sequence,
            modality_mask: h.modality_mask,
            flags: h.flags,
            started_ns: h.started_ns.to_vec(),
            finished_ns: h.finished_ns.to_vec(),
            sent_ns: h.sent_ns,
            data,
        }
    }

    /// The header this message was recorded from.
    pub fn header(&self) -> Result<TensorHeader, String> {
        let dtype = DType::from_name(&self.dtype).ok_or_else(|| format!("unknown dtype `{}`", self.dtype))?;
        if self.shape.len() > MAX_RANK
            || self.started_ns.len() != N_STAGES
            || self.finished_ns.len() != N_STAGES
        {
            return Err("malformed tensor header".into());
        }
        let shape: Vec<usize> = self.shape.iter().map(|&d| d as usize).collect();
        let mut h = TensorHeader::new(self.clip_id, dtype, &shape);
        h.schema_version = self.schema_version;
        h.modality = self.modality;
        h.sequence = self.sequence;
        h.modality_mask = self.modality_mask;
        h.flags = self.flags;
        h.started_ns.copy_from_slice(&self.started_ns);
        h.finished_ns.copy_from_slice(&self.finished_ns);
        h.sent_ns = self.sent_ns;
        if h.num_elements() * dtype.size_bytes() != self.data.len() {
            return Err(format!("{} payload bytes for shape {:?} of {}", self.data.len(), shape, self.dtype));
        }
        Ok(h)
    }
}

fn field(name: &str, number: i32, ty: Type, label: Label, type_name: Option<&str>) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.into()),
        number: Some(number),
        r#type: Some(ty as i32),
        label: Some(label as i32),
        type_name: type_name.map(String::from),
        json_name: Some(name.into()),
        ..Default::default()
    }
}

fn timestamp_file() -> FileDescriptorProto {
    use Label::Optional as O;
    FileDescriptorProto {
        name: Some("google/protobuf/timestamp.proto".into()),
        package: Some("google.protobuf".into()),
        message_type: vec![DescriptorProto {
            name: Some("Timestamp".into()),
            field: vec![field("seconds", 1, Type::Int64, O, None), field("nanos", 2, Type::Int32, O, None)],
            ..Default::default()
        }],
        syntax: Some("proto3".into()),
        ..Default::default()
    }
}

/// The `FileDescriptorSet` of `foxglove.RawImage`.
pub fn image_schema() -> Vec<u8> {
    use Label::Optional as O;
    let file = FileDescriptorProto {
        name: Some("foxglove/RawImage.proto".into()),
        package: Some("foxglove".into()),
        dependency: vec!["google/protobuf/timestamp.proto".into()],
        message_type: vec![DescriptorProto {
            name: Some("RawImage".into()),
            field: vec![
                field("timestamp", 1, Type::Message, O, Some(".google.protobuf.Timestamp")),
                field("frame_id", 7, Type::String, O, None),
                field("width", 2, Type::Fixed32, O, None),
                field("height", 3, Type::Fixed32, O, None),
                field("encoding", 4, Type::String, O, None),
                field("step", 5, Type::Fixed32, O, None),
                field("data", 6, Type::Bytes, O, None),
            ],
            ..Default::default()
        }],
        syntax: Some("proto3".into()),
        ..Default::default()
    };
    FileDescriptorSet { file: vec![timestamp_file(), file] }.encode_to_vec()
}

/// The `FileDescriptorSet` of `mmsim.Tensor`.
pub fn tensor_schema() -> Vec<u8> {
    use Label::{Optional as O, Repeated as R};
    let file = FileDescriptorProto {
        name: Some("mmsim/Tensor.proto".into()),
        package: Some("mmsim".into()),
        message_type: vec![DescriptorProto {
            name: Some("Tensor".into()),
            field: vec![
                field("schema_version", 1, Type::Uint32, O, None),
                field("dtype", 2, Type::String, O, None),
                field("modality", 3, Type::Uint32, O, None),
                field("shape", 4, Type::Uint32, R, None),
                field("clip_id", 5, Type::Uint64, O, None),
                field("sequence", 6, Type::Uint64, O, None),
                field("modality_mask", 7, Type::Uint32, O, None),
                field("flags", 8, Type::Uint32, O, None),
                field("started_ns", 9, Type::Uint64, R, None),
                field("finished_ns", 10, Type::Uint64, R, None),
                field("sent_ns", 11, Type::Uint64, O, None),
                field("data", 12, Type::Bytes, O, None),
            ],
            ..Default::default()
        }],
        syntax: Some("proto3".into()),
        ..Default::default()
    };
    FileDescriptorSet { file: vec![file] }.encode_to_vec()
}

/// A JSON schema for any object, for the JSON channels.
pub const JSON_SCHEMA: &str = r#"{"type": "object"}"#;

/// A recorded tensor message.
#[derive(Debug, Clone)]
pub struct Recorded {
    pub topic: String,
    pub log_time: u64,
    pub header: TensorHeader,
    pub data: Vec<u8>,
}

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("cannot read `{}`", .0.display())]
    Io(std::path::PathBuf, #[source] std::io::Error),
    #[error("`{}` is not a valid MCAP file: {}", .0.display(), .1)]
    Mcap(std::path::PathBuf, String),
    #[error("`{}`: message {index} on `{topic}`: {cause}", .file.display())]
    Message { file: std::path::PathBuf, topic: String, index: usize, cause: String },
}

/// Every `mmsim.Tensor` message of the recording, in log-time order. A file cut short (its
/// writer was killed) is read up to its last complete chunk.
pub fn read_tensors(path: &Path) -> Result<Vec<Recorded>, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError::Io(path.into(), e))?;
    let mut out = Vec::new();
    let mut channels: BTreeMap<u16, (String, bool)> = BTreeMap::new();
    let mut reader =
        mcap::read::LinearReader::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| ReadError::Mcap(path.into(), e.to_string()))?;
    for (index, record) in reader.by_ref().enumerate() {
        let record = match record {
            Ok(r) => r,
            // A killed writer leaves a partial record at the end: stop there.
            Err(_) => break,
        };
        match record {
            mcap::records::Record::Channel(c) => {
                let is_tensor = c.message_encoding == "protobuf" && !c.topic.ends_with(IMAGE_SUFFIX);
                channels.insert(c.id, (c.topic.trim_start_matches('/').to_string(), is_tensor));
            }
            mcap::records::Record::Chunk { header, data } => {
                let decompressed = mcap::read::ChunkReader::new(header, &data)
                    .map_err(|e| ReadError::Mcap(path.into(), e.to_string()))?;
                for rec in decompressed {
                    let Ok(rec) = rec else { break };
                    match rec {
                        mcap::records::Record::Channel(c) => {
                            let is_tensor =
                                c.message_encoding == "protobuf" && !c.topic.ends_with(IMAGE_SUFFIX);
                            channels.insert(c.id, (c.topic.trim_start_matches('/').to_string(), is_tensor));
                        }
                        mcap::records::Record::Message { header, data } => {
                            push(&mut out, &channels, header, &data, path, index)?
                        }
                        _ => {}
                    }
                }
            }
            mcap::records::Record::Message { header, data } => {
                push(&mut out, &channels, header, &data, path, index)?
            }
            _ => {}
        }
    }
    out.sort_by_key(|r| (r.log_time, r.header.sequence));
    Ok(out)
}

fn push(
    out: &mut Vec<Recorded>,
    channels: &BTreeMap<u16, (String, bool)>,
    header: mcap::records::MessageHeader,
    data: &[u8],
    path: &Path,
    index: usize,
) -> Result<(), ReadError> {
    let Some((topic, true)) = channels.get(&header.channel_id) else { return Ok(()) };
    let err = |cause: String| ReadError::Message { file: path.into(), topic: topic.clone(), index, cause };
    let t = Tensor::decode(data).map_err(|e| err(e.to_string()))?;
    let h = t.header().map_err(err)?;
    out.push(Recorded { topic: topic.clone(), log_time: header.log_time, header: h, data: t.data });
    Ok(())
}
