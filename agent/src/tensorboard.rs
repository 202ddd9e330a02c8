//! TensorBoard event files: RUN/tb/events.out.tfevents.SECONDS.HOST.PID.fowm, one per process
//! (a resumed run adds one; TensorBoard reads them as one run). Each record is TFRecord framing
//! (length, its masked CRC-32C, the bytes, their masked CRC-32C) around a protobuf `Event` holding
//! scalar summaries, the subset of tensorflow/core/util/event.proto and summary.proto TensorBoard's
//! scalar dashboard reads. Every event is flushed as it is written, so a crash keeps it.

use anyhow::Context;
use prost::Message;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// The event file format TensorBoard expects in a file's first event.
const FILE_VERSION: &str = "brain.Event:2";

/// tensorflow.Event: when, at which step, and what (the file's version first, then summaries).
#[derive(Clone, PartialEq, Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5")]
    what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// tensorflow.Summary: tagged values.
#[derive(Clone, PartialEq, Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// tensorflow.Summary.Value with a `simple_value` (a scalar; set even when 0, as the oneof needs).
#[derive(Clone, PartialEq, Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

/// CRC-32C as TFRecord stores it (rotated and offset, so that a CRC of data holding CRCs is safe).
fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One record in TFRecord framing.
fn record(data: &[u8]) -> Vec<u8> {
    let length = (data.len() as u64).to_le_bytes();
    let mut framed = Vec::with_capacity(data.len() + 16);
    framed.extend_from_slice(&length);
    framed.extend_from_slice(&masked_crc(&length).to_le_bytes());
    framed.extend_from_slice(data);
    framed.extend_from_slice(&masked_crc(data).to_le_bytes());
    framed
}

/// Seconds since the Unix epoch.
fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// An open event file of a run.
pub struct EventWriter {
    file: File,
    path: PathBuf,
}

impl EventWriter {
    /// Opens a new event file in `dir` (created if missing) and writes its version event.
    pub fn create(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_owned())
            .ok()
            .filter(|h| {
                !h.is_empty() && h.chars().all(|c| c.is_ascii_alphanumeric() || "-_".contains(c))
            })
            .unwrap_or_else(|| "localhost".to_owned());
        let seconds = now() as u64;
        let name = format!("events.out.tfevents.{seconds}.{host}.{}.fowm", std::process::id());
        let path = dir.join(name);
        let file = OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut writer = Self { file, path };
        let version = Event {
            wall_time: now(),
            step: 0,
            what: Some(What::FileVersion(FILE_VERSION.to_owned())),
        };
        writer.write(&version)?;
        Ok(writer)
    }

    /// The event file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes the scalars `(tag, value)` at `step` as one event; non-finite values are left out
    /// (TensorBoard draws no point for them either way).
    pub fn scalars<T: Into<String>>(
        &mut self,
        step: usize,
        scalars: impl IntoIterator<Item = (T, f64)>,
    ) -> anyhow::Result<()> {
        let value: Vec<SummaryValue> = scalars
            .into_iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(tag, v)| SummaryValue { tag: tag.into(), simple_value: Some(v as f32) })
            .collect();
        if value.is_empty() {
            return Ok(());
        }
        let event = Event {
            wall_time: now(),
            step: step as i64,
            what: Some(What::Summary(Summary { value })),
        };
        self.write(&event)
    }

    fn write(&mut self, event: &Event) -> anyhow::Result<()> {
        let framed = record(&event.encode_to_vec());
        self.file
            .write_all(&framed)
            .and_then(|()| self.file.flush())
            .with_context(|| format!("cannot write {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_is_castagnolis_checksum() {
        // CRC-32C of "123456789" is 0xe3069283 (RFC 3720's check value), not zlib's CRC-32.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
    }

    #[test]
    fn records_are_framed_with_their_length_and_checksums() {
        let framed = record(b"abc");
        assert_eq!(framed.len(), 8 + 4 + 3 + 4);
        assert_eq!(&framed[..8], &3u64.to_le_bytes());
        assert_eq!(&framed[12..15], b"abc");
        assert_eq!(&framed[15..], &masked_crc(b"abc").to_le_bytes());
    }

    #[test]
    fn a_zero_scalar_is_encoded_not_dropped() {
        let value = SummaryValue { tag: "x".into(), simple_value: Some(0.0) };
        // tag 1 (string "x"), then tag 2 as a fixed32 (0x15) with four zero bytes.
        assert_eq!(value.encode_to_vec(), [0x0a, 0x01, b'x', 0x15, 0, 0, 0, 0]);
    }
}
