//! The RGB + label data set, one MCAP file.
//!
//! Three channels that Foxglove opens as they are: `/camera/rgb` (`rgb8`) and `/camera/labels`
//! (`mono8`, one class id per pixel) as ROS 2 `sensor_msgs/msg/Image` in CDR, and
//! `/camera/info` (JSON: track, weather, seed, episode, step) — the three messages of a frame
//! share a sequence number and a log time. The data set's statistics (class frequencies over
//! the training split and the loss weights derived from them) are a metadata record named
//! `latentdrive.dataset`.

use latentdrive_common::classes::NUM_CLASSES;
use latentdrive_common::config::{TrackKind, Weather};
use latentdrive_common::image::{IMAGE_SIZE, LABEL_BYTES, RGB_BYTES};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

pub const TOPIC_RGB: &str = "/camera/rgb";
pub const TOPIC_LABELS: &str = "/camera/labels";
pub const TOPIC_INFO: &str = "/camera/info";
/// Name of the metadata record that holds [`DatasetStats`].
pub const STATS_METADATA: &str = "latentdrive.dataset";
/// Time between frames in the file's clock, nanoseconds (Foxglove plays it at 10 Hz).
const FRAME_NS: u64 = 100_000_000;

const IMAGE_SCHEMA: &str = "std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

const INFO_SCHEMA: &str = r#"{"type":"object","properties":{"track":{"type":"string"},"weather":{"type":"string"},"seed":{"type":"integer"},"episode":{"type":"integer"},"step":{"type":"integer"}}}"#;

/// Data set failures; every one names the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable MCAP file: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{path}: malformed {topic} message #{sequence}: {reason}")]
    Malformed {
        path: PathBuf,
        topic: String,
        sequence: u32,
        reason: String,
    },
    #[error("{path}: damaged MCAP record: {reason}")]
    Record { path: PathBuf, reason: String },
    #[error("{path}: frame #{sequence} is missing its {missing}")]
    Incomplete {
        path: PathBuf,
        sequence: u32,
        missing: &'static str,
    },
    #[error("{path}: holds no frames")]
    Empty { path: PathBuf },
}

/// Where a frame comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameInfo {
    pub track: TrackKind,
    pub weather: Weather,
    pub seed: u64,
    pub episode: u64,
    pub step: u32,
}

/// One camera frame: RGB (128×128×3) and labels (128×128 class ids).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub info: FrameInfo,
    pub rgb: Vec<u8>,
    pub labels: Vec<u8>,
}

/// Statistics saved with a data set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    pub frames: u64,
    /// Frames whose weather is not held out.
    pub train_frames: u64,
    /// Weather presets kept out of the training split.
    pub held_out_weather: Vec<Weather>,
    /// Pixels of each class over the training split.
    pub class_pixels: Vec<u64>,
    /// `class_pixels` over their sum.
    pub class_frequency: Vec<f64>,
    /// Loss weights `w_j ∝ 1/freq_j`, normalized to sum to 1; 0 for classes that never occur.
    pub class_weights: Vec<f64>,
}

impl DatasetStats {
    /// Statistics from per-class pixel counts of the training split.
    pub fn from_counts(
        class_pixels: [u64; NUM_CLASSES],
        frames: u64,
        train_frames: u64,
        held_out_weather: Vec<Weather>,
    ) -> Self {
        DatasetStats {
            frames,
            train_frames,
            held_out_weather,
            class_frequency: class_frequency(&class_pixels).to_vec(),
            class_weights: class_weights(&class_pixels).to_vec(),
            class_pixels: class_pixels.to_vec(),
        }
    }
}

/// Each class's share of all pixels (zeros when there are none).
pub fn class_frequency(pixels: &[u64; NUM_CLASSES]) -> [f64; NUM_CLASSES] {
    let total: u64 = pixels.iter().sum();
    pixels.map(|p| {
        if total == 0 {
            0.0
        } else {
            p as f64 / total as f64
        }
    })
}

/// Loss weights `w_j ∝ 1/freq_j` over the classes that occur, normalized to sum to 1;
/// classes that never occur get weight 0.
pub fn class_weights(pixels: &[u64; NUM_CLASSES]) -> [f64; NUM_CLASSES] {
    let freq = class_frequency(pixels);
    let inv = freq.map(|f| if f > 0.0 { 1.0 / f } else { 0.0 });
    let sum: f64 = inv.iter().sum();
    inv.map(|w| if sum > 0.0 { w / sum } else { 0.0 })
}

/// Adds a label image's pixels to per-class counts.
pub fn count_classes(labels: &[u8], counts: &mut [u64; NUM_CLASSES]) {
    for &id in labels {
        if let Some(c) = counts.get_mut(id as usize) {
            *c += 1;
        }
    }
}

// ---- CDR (XCDR1, little endian) for sensor_msgs/msg/Image --------------------------------

fn align(buf: &mut Vec<u8>, n: usize) {
    // Alignment counts from the end of the 4-byte encapsulation header.
    while !(buf.len() - 4).is_multiple_of(n) {
        buf.push(0);
    }
}

fn put_u32(buf: &mut Vec<u8>, v: u32) {
    align(buf, 4);
    buf.extend_from_slice(&v.to_le_bytes());
}

fn put_string(buf: &mut Vec<u8>, s: &str) {
    put_u32(buf, s.len() as u32 + 1);
    buf.extend_from_slice(s.as_bytes());
    buf.push(0);
}

/// Encodes an image message.
pub fn encode_image(stamp_ns: u64, encoding: &str, channels: u32, data: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(data.len() + 64);
    b.extend_from_slice(&[0, 1, 0, 0]);
    put_u32(&mut b, (stamp_ns / 1_000_000_000) as u32);
    put_u32(&mut b, (stamp_ns % 1_000_000_000) as u32);
    put_string(&mut b, "camera");
    put_u32(&mut b, IMAGE_SIZE);
    put_u32(&mut b, IMAGE_SIZE);
    put_string(&mut b, encoding);
    b.push(0);
    put_u32(&mut b, IMAGE_SIZE * channels);
    put_u32(&mut b, data.len() as u32);
    b.extend_from_slice(data);
    b
}

struct Cursor<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn u32(&mut self) -> Result<u32, String> {
        while !(self.at - 4).is_multiple_of(4) {
            self.at += 1;
        }
        let bytes = self.bytes(4)?;
        Ok(u32::from_le_bytes(
            bytes.try_into().map_err(|_| "truncated")?,
        ))
    }

    fn bytes(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).ok_or("truncated")?;
        let out = self.buf.get(self.at..end).ok_or("truncated")?;
        self.at = end;
        Ok(out)
    }

    fn string(&mut self) -> Result<&'a str, String> {
        let n = self.u32()? as usize;
        if n == 0 {
            return Err("string without terminator".into());
        }
        let raw = self.bytes(n)?;
        std::str::from_utf8(&raw[..n - 1]).map_err(|_| "string is not UTF-8".into())
    }
}

/// Decodes an image message, checking that it is `encoding`, 128×128, `channels` deep.
pub fn decode_image<'a>(msg: &'a [u8], encoding: &str, channels: u32) -> Result<&'a [u8], String> {
    if msg.len() < 4 || msg[..2] != [0, 1] {
        return Err("not little-endian CDR".into());
    }
    let mut c = Cursor { buf: msg, at: 4 };
    c.u32()?;
    c.u32()?;
    c.string()?;
    let (h, w) = (c.u32()?, c.u32()?);
    let enc = c.string()?;
    c.bytes(1)?;
    let step = c.u32()?;
    let n = c.u32()? as usize;
    if h != IMAGE_SIZE || w != IMAGE_SIZE || enc != encoding || step != IMAGE_SIZE * channels {
        return Err(format!(
            "expected {encoding} {IMAGE_SIZE}×{IMAGE_SIZE}, found {enc} {w}×{h} step {step}"
        ));
    }
    if n != (IMAGE_SIZE * IMAGE_SIZE * channels) as usize {
        return Err(format!("data is {n} bytes"));
    }
    c.bytes(n)
}

// ---- writing and reading ------------------------------------------------------------------

/// Writes frames to an MCAP file (zstd-compressed chunks).
pub struct DatasetWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<std::fs::File>>,
    rgb: u16,
    labels: u16,
    info: u16,
    sequence: u32,
}

impl DatasetWriter {
    /// A data set file (`/camera/info` carries [`FrameInfo`]).
    pub fn create(path: &Path) -> Result<Self, DatasetError> {
        Self::create_with_info(path, "latentdrive.FrameInfo", INFO_SCHEMA)
    }

    /// An image recording whose `/camera/info` messages follow `schema` (JSON Schema text).
    pub fn create_with_info(
        path: &Path,
        schema_name: &str,
        schema: &str,
    ) -> Result<Self, DatasetError> {
        let io = |source| DatasetError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mcap_err = |source| DatasetError::Mcap {
            path: path.to_path_buf(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let file = std::fs::File::create(path).map_err(io)?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("ros2")
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        let image = writer
            .add_schema("sensor_msgs/msg/Image", "ros2msg", IMAGE_SCHEMA.as_bytes())
            .map_err(mcap_err)?;
        let info_schema = writer
            .add_schema(schema_name, "jsonschema", schema.as_bytes())
            .map_err(mcap_err)?;
        let none = BTreeMap::new();
        let rgb = writer
            .add_channel(image, TOPIC_RGB, "cdr", &none)
            .map_err(mcap_err)?;
        let labels = writer
            .add_channel(image, TOPIC_LABELS, "cdr", &none)
            .map_err(mcap_err)?;
        let info = writer
            .add_channel(info_schema, TOPIC_INFO, "json", &none)
            .map_err(mcap_err)?;
        Ok(DatasetWriter {
            path: path.to_path_buf(),
            writer,
            rgb,
            labels,
            info,
            sequence: 0,
        })
    }

    fn mcap_err(&self, source: mcap::McapError) -> DatasetError {
        DatasetError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// Appends one frame.
    pub fn write(
        &mut self,
        info: &FrameInfo,
        rgb: &[u8],
        labels: &[u8],
    ) -> Result<(), DatasetError> {
        let json = serde_json::to_vec(info).expect("frame info serializes");
        self.write_json(&json, rgb, labels)
    }

    /// Appends one frame whose info message is `json`.
    pub fn write_json(
        &mut self,
        json: &[u8],
        rgb: &[u8],
        labels: &[u8],
    ) -> Result<(), DatasetError> {
        assert_eq!(rgb.len(), RGB_BYTES);
        assert_eq!(labels.len(), LABEL_BYTES);
        let t = self.sequence as u64 * FRAME_NS;
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: t,
            publish_time: t,
        };
        for (channel, data) in [
            (self.rgb, encode_image(t, "rgb8", 3, rgb)),
            (self.labels, encode_image(t, "mono8", 1, labels)),
            (self.info, json.to_vec()),
        ] {
            let h = header(channel);
            self.writer
                .write_to_known_channel(&h, &data)
                .map_err(|e| self.mcap_err(e))?;
        }
        self.sequence += 1;
        Ok(())
    }

    pub fn frames(&self) -> u32 {
        self.sequence
    }

    /// Writes the summary and closes a recording that has no data-set statistics.
    pub fn close(mut self) -> Result<(), DatasetError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        Ok(())
    }

    /// Writes the statistics record and the summary, and closes the file.
    pub fn finish(mut self, stats: &DatasetStats) -> Result<(), DatasetError> {
        let mut metadata = BTreeMap::new();
        metadata.insert(
            "json".to_string(),
            serde_json::to_string(stats).expect("stats serialize"),
        );
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: STATS_METADATA.to_string(),
                metadata,
            })
            .map_err(|e| self.mcap_err(e))?;
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        Ok(())
    }
}

/// A whole data set in memory.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub frames: Vec<Frame>,
    pub stats: Option<DatasetStats>,
}

/// Reads every frame of an MCAP data set. Malformed, truncated or incomplete files are errors
/// naming the file, never panics.
pub fn read_dataset(path: &Path) -> Result<Dataset, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_dataset(&bytes, path)
}

/// What a data set's records hold, gathered in one pass.
#[derive(Default)]
struct Collected {
    topics: BTreeMap<u16, String>,
    rgb: BTreeMap<u32, Vec<u8>>,
    labels: BTreeMap<u32, Vec<u8>>,
    infos: BTreeMap<u32, FrameInfo>,
    stats: Option<DatasetStats>,
}

impl Collected {
    fn record(&mut self, opcode: u8, data: &[u8]) -> Result<(), ReadError> {
        match opcode {
            mcap::records::op::CHANNEL => {
                let (id, topic) = records::channel(data)?;
                self.topics.insert(id, topic);
            }
            mcap::records::op::MESSAGE => {
                let (channel, sequence, data) = records::message(data)?;
                let topic = self.topics.get(&channel).ok_or_else(|| {
                    ReadError::Record(format!("message on unknown channel {channel}"))
                })?;
                self.message(topic.clone(), sequence, data)?;
            }
            mcap::records::op::METADATA => {
                let (name, entries) = records::metadata(data)?;
                if name == STATS_METADATA {
                    let json = entries.get("json").map(String::as_str).unwrap_or("");
                    self.stats = Some(serde_json::from_str(json).map_err(|e| {
                        ReadError::Malformed(STATS_METADATA.into(), 0, e.to_string())
                    })?);
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn message(&mut self, topic: String, sequence: u32, data: &[u8]) -> Result<(), ReadError> {
        let malformed = |reason: String| ReadError::Malformed(topic.clone(), sequence, reason);
        match topic.as_str() {
            TOPIC_RGB => {
                let data = decode_image(data, "rgb8", 3).map_err(malformed)?;
                self.rgb.insert(sequence, data.to_vec());
            }
            TOPIC_LABELS => {
                let data = decode_image(data, "mono8", 1).map_err(malformed)?;
                if let Some(bad) = data.iter().find(|&&id| id as usize >= NUM_CLASSES) {
                    return Err(malformed(format!("class id {bad} out of range")));
                }
                self.labels.insert(sequence, data.to_vec());
            }
            TOPIC_INFO => {
                let info: FrameInfo =
                    serde_json::from_slice(data).map_err(|e| malformed(e.to_string()))?;
                self.infos.insert(sequence, info);
            }
            _ => {}
        }
        Ok(())
    }
}

/// A read failure before the file's name is attached.
#[derive(Debug)]
enum ReadError {
    Mcap(mcap::McapError),
    /// A record whose fields do not fit it.
    Record(String),
    /// (topic, sequence, reason)
    Malformed(String, u32, String),
}

impl ReadError {
    fn in_file(self, path: &Path) -> DatasetError {
        let path = path.to_path_buf();
        match self {
            ReadError::Mcap(source) => DatasetError::Mcap { path, source },
            ReadError::Record(reason) => DatasetError::Record { path, reason },
            ReadError::Malformed(topic, sequence, reason) => DatasetError::Malformed {
                path,
                topic,
                sequence,
                reason,
            },
        }
    }
}

/// MCAP records read with mcap's sans-io reader under a record length limit, and the few
/// this reader uses (chunks, channels, messages, metadata) parsed here with every length
/// checked against its record. mcap's own record parsers trust the lengths in a file: fuzzing
/// found a damaged file making them reserve 4 GB for a string, a damaged chunk making them
/// panic reserving 2⁶³ bytes, and a record running past the end of its uncompressed chunk
/// making them subtract past zero (a panic with overflow checks, a misread without).
mod records {
    use super::ReadError;
    use std::collections::BTreeMap;
    use std::io::Read;

    /// The longest record read, and the largest chunk opened (a camera frame is 49 kB).
    pub const MAX_RECORD: usize = 64 << 20;
    /// MCAP's chunk opcode.
    const CHUNK: u8 = 0x06;

    /// Calls `f(opcode, body)` for every record of the file, those inside chunks included.
    pub fn read(
        bytes: &[u8],
        mut f: impl FnMut(u8, &[u8]) -> Result<(), ReadError>,
    ) -> Result<(), ReadError> {
        use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let options = LinearReaderOptions::default()
            .with_record_length_limit(MAX_RECORD)
            .with_emit_chunks(true);
        let mut reader = LinearReader::new_with_options(options);
        let mut at = 0;
        while let Some(event) = reader.next_event() {
            match event.map_err(ReadError::Mcap)? {
                LinearReadEvent::ReadRequest(want) => {
                    let n = want.min(bytes.len() - at);
                    reader.insert(n).copy_from_slice(&bytes[at..at + n]);
                    reader.notify_read(n);
                    at += n;
                }
                LinearReadEvent::Record {
                    opcode: CHUNK,
                    data,
                } => chunk_records(&open_chunk(data)?, &mut f)?,
                LinearReadEvent::Record { opcode, data } => f(opcode, data)?,
            }
        }
        Ok(())
    }

    /// A chunk record's records, decompressed (none, zstd or lz4) into at most its declared
    /// size (at most [`MAX_RECORD`]) and checked against its CRC (except in a fuzzing build:
    /// `cargo afl` sets `cfg(fuzzing)`, so that mutations reach the records behind it).
    fn open_chunk(data: &[u8]) -> Result<Vec<u8>, ReadError> {
        let mut c = Fields { buf: data, at: 0 };
        c.take(16, "chunk start and end times")?;
        let size = c.u64("chunk size")?;
        let crc = c.u32("chunk CRC")?;
        let compression = c.string("chunk compression")?;
        let len = c.u64("chunk records length")?;
        let packed = c.take(usize::try_from(len).unwrap_or(usize::MAX), "chunk records")?;
        let size = usize::try_from(size)
            .ok()
            .filter(|&s| s <= MAX_RECORD)
            .ok_or_else(|| ReadError::Record(format!("a chunk of {size} bytes")))?;
        let bad = |what: String| ReadError::Record(format!("chunk: {what}"));
        let out = match compression.as_str() {
            "" => packed.to_vec(),
            "zstd" => {
                zstd::bulk::decompress(packed, size).map_err(|e| bad(format!("zstd: {e}")))?
            }
            "lz4" => {
                let mut out = Vec::new();
                lz4::Decoder::new(packed)
                    .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut out))
                    .map_err(|e| bad(format!("lz4: {e}")))?;
                out
            }
            other => return Err(bad(format!("unknown compression `{other}`"))),
        };
        if out.len() != size {
            return Err(bad(format!("{} bytes, declared {size}", out.len())));
        }
        if crc != 0 && !cfg!(fuzzing) && crc32fast::hash(&out) != crc {
            return Err(bad("CRC mismatch".into()));
        }
        Ok(out)
    }

    /// Calls `f` for each record in a chunk's records; none may run past the chunk's end, and
    /// none may be a chunk.
    fn chunk_records(
        records: &[u8],
        f: &mut impl FnMut(u8, &[u8]) -> Result<(), ReadError>,
    ) -> Result<(), ReadError> {
        let mut r = Fields {
            buf: records,
            at: 0,
        };
        while r.at < records.len() {
            let opcode = r.take(1, "record opcode")?[0];
            let len = r.u64("record length")?;
            let body = r.take(
                usize::try_from(len).unwrap_or(usize::MAX),
                "a chunk's record",
            )?;
            if opcode == CHUNK {
                return Err(ReadError::Record("a chunk inside a chunk".into()));
            }
            f(opcode, body)?;
        }
        Ok(())
    }

    /// Little-endian fields of one record; running past its end is an error.
    struct Fields<'a> {
        buf: &'a [u8],
        at: usize,
    }

    impl<'a> Fields<'a> {
        fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], ReadError> {
            let end = self.at.checked_add(n).filter(|&e| e <= self.buf.len());
            let end =
                end.ok_or_else(|| ReadError::Record(format!("{what} runs past its record")))?;
            let out = &self.buf[self.at..end];
            self.at = end;
            Ok(out)
        }

        fn u16(&mut self, what: &str) -> Result<u16, ReadError> {
            let b = self.take(2, what)?;
            Ok(u16::from_le_bytes([b[0], b[1]]))
        }

        fn u32(&mut self, what: &str) -> Result<u32, ReadError> {
            let b = self.take(4, what)?;
            Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        }

        fn u64(&mut self, what: &str) -> Result<u64, ReadError> {
            let b: [u8; 8] = self.take(8, what)?.try_into().unwrap_or_default();
            Ok(u64::from_le_bytes(b))
        }

        fn string(&mut self, what: &str) -> Result<String, ReadError> {
            let n = self.u32(what)? as usize;
            let raw = self.take(n, what)?;
            String::from_utf8(raw.to_vec())
                .map_err(|_| ReadError::Record(format!("{what} is not UTF-8")))
        }
    }

    /// A channel record: its id and topic.
    pub fn channel(data: &[u8]) -> Result<(u16, String), ReadError> {
        let mut f = Fields { buf: data, at: 0 };
        let id = f.u16("channel id")?;
        f.u16("schema id")?;
        Ok((id, f.string("topic")?))
    }

    /// A message record: its channel, sequence number and data.
    pub fn message(data: &[u8]) -> Result<(u16, u32, &[u8]), ReadError> {
        let mut f = Fields { buf: data, at: 0 };
        let channel = f.u16("channel id")?;
        let sequence = f.u32("sequence")?;
        f.take(16, "log and publish times")?;
        Ok((channel, sequence, &data[f.at..]))
    }

    /// A metadata record: its name and entries.
    pub fn metadata(data: &[u8]) -> Result<(String, BTreeMap<String, String>), ReadError> {
        let mut f = Fields { buf: data, at: 0 };
        let name = f.string("metadata name")?;
        let len = f.u32("metadata length")? as usize;
        let mut map = Fields {
            buf: f.take(len, "metadata entries")?,
            at: 0,
        };
        let mut entries = BTreeMap::new();
        while map.at < map.buf.len() {
            let key = map.string("metadata key")?;
            entries.insert(key, map.string("metadata value")?);
        }
        Ok((name, entries))
    }
}

/// Reads every frame of a data set held in memory; `path` names it in errors.
pub fn parse_dataset(bytes: &[u8], path: &Path) -> Result<Dataset, DatasetError> {
    let mut got = Collected::default();
    records::read(bytes, |opcode, data| got.record(opcode, data)).map_err(|e| e.in_file(path))?;
    let Collected {
        mut rgb,
        mut labels,
        infos,
        stats,
        ..
    } = got;
    let mut frames = Vec::with_capacity(infos.len());
    for (seq, info) in infos {
        let incomplete = |missing| DatasetError::Incomplete {
            path: path.to_path_buf(),
            sequence: seq,
            missing,
        };
        frames.push(Frame {
            info,
            rgb: rgb.remove(&seq).ok_or_else(|| incomplete("RGB image"))?,
            labels: labels
                .remove(&seq)
                .ok_or_else(|| incomplete("label image"))?,
        });
    }
    if frames.is_empty() {
        return Err(DatasetError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(Dataset { frames, stats })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("ld-ds-{name}-{}.mcap", std::process::id()))
    }

    fn frame(k: u8) -> Frame {
        Frame {
            info: FrameInfo {
                track: TrackKind::ALL[k as usize % 4],
                weather: Weather::ALL[k as usize % 5],
                seed: 1000 + k as u64,
                episode: k as u64 / 3,
                step: k as u32 * 7,
            },
            rgb: (0..RGB_BYTES)
                .map(|i| (i as u8).wrapping_mul(k.wrapping_add(3)))
                .collect(),
            labels: (0..LABEL_BYTES)
                .map(|i| ((i + k as usize) % 13) as u8)
                .collect(),
        }
    }

    fn stats() -> DatasetStats {
        let mut counts = [0u64; NUM_CLASSES];
        counts[7] = 30;
        counts[0] = 10;
        DatasetStats::from_counts(counts, 5, 4, vec![Weather::Sunset])
    }

    #[test]
    fn frames_read_back_equal_frames_written() {
        let path = temp("roundtrip");
        let frames: Vec<Frame> = (0..5).map(frame).collect();
        let mut w = DatasetWriter::create(&path).unwrap();
        for f in &frames {
            w.write(&f.info, &f.rgb, &f.labels).unwrap();
        }
        w.finish(&stats()).unwrap();
        let ds = read_dataset(&path).unwrap();
        assert_eq!(ds.frames, frames);
        assert_eq!(ds.stats, Some(stats()));
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn truncated_or_garbage_files_are_errors_naming_the_file() {
        let path = temp("trunc");
        let mut w = DatasetWriter::create(&path).unwrap();
        for k in 0..3 {
            let f = frame(k);
            w.write(&f.info, &f.rgb, &f.labels).unwrap();
        }
        w.finish(&stats()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for cut in [0, 7, 100, bytes.len() / 2, bytes.len() - 9] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let err = read_dataset(&path).unwrap_err().to_string();
            assert!(
                err.contains(&path.display().to_string()),
                "cut {cut}: {err}"
            );
        }
        std::fs::write(&path, b"definitely not an mcap file").unwrap();
        let err = read_dataset(&path).unwrap_err().to_string();
        assert!(err.contains("not a readable MCAP"), "{err}");
        let missing = temp("missing");
        assert!(
            read_dataset(&missing)
                .unwrap_err()
                .to_string()
                .contains(&missing.display().to_string())
        );
        std::fs::remove_file(&path).unwrap();
    }

    /// An MCAP file of a header and one chunk of `records` (with a right CRC), then a footer.
    fn file_with_chunk(compression: &str, records: &[u8]) -> Vec<u8> {
        fn record(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
            out.push(opcode);
            out.extend_from_slice(&(body.len() as u64).to_le_bytes());
            out.extend_from_slice(body);
        }
        let string = |s: &str| [&(s.len() as u32).to_le_bytes()[..], s.as_bytes()].concat();
        let mut out = b"\x89MCAP0\r\n".to_vec();
        record(&mut out, 0x01, &[string("ros2"), string("test")].concat());
        let mut chunk = vec![0u8; 16];
        chunk.extend_from_slice(&(records.len() as u64).to_le_bytes());
        chunk.extend_from_slice(&crc32fast::hash(records).to_le_bytes());
        chunk.extend_from_slice(&string(compression));
        chunk.extend_from_slice(&(records.len() as u64).to_le_bytes());
        chunk.extend_from_slice(records);
        record(&mut out, 0x06, &chunk);
        record(&mut out, 0x02, &[0u8; 20]);
        out.extend_from_slice(b"\x89MCAP0\r\n");
        out
    }

    #[test]
    fn damaged_chunks_are_errors_not_panics() {
        // A channel record inside the chunk whose length runs 100 bytes past the chunk's end,
        // with the chunk's CRC right: mcap 0.26's own chunk reader subtracts past zero here.
        let mut overrun = vec![0x04];
        overrun.extend_from_slice(&200u64.to_le_bytes());
        overrun.extend_from_slice(&[0u8; 100]);
        let nested = [&[0x06u8][..], &0u64.to_le_bytes()].concat();
        for (what, file) in [
            ("overrun", file_with_chunk("", &overrun)),
            ("nested", file_with_chunk("", &nested)),
            ("compression", file_with_chunk("brotli", &overrun)),
            ("zstd", file_with_chunk("zstd", &overrun)),
        ] {
            let err = parse_dataset(&file, Path::new("x.mcap"))
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("x.mcap") && err.contains("chunk"),
                "{what}: {err}"
            );
        }
        // The same file with a well-formed chunk reads on (to no frames: an error of its own).
        let fine = file_with_chunk("", &[]);
        let err = parse_dataset(&fine, Path::new("x.mcap"))
            .unwrap_err()
            .to_string();
        assert!(!err.contains("chunk"), "{err}");
    }

    #[test]
    fn image_decoder_rejects_bad_messages() {
        let ok = encode_image(5, "mono8", 1, &vec![3u8; LABEL_BYTES]);
        assert_eq!(decode_image(&ok, "mono8", 1).unwrap().len(), LABEL_BYTES);
        assert!(decode_image(&ok, "rgb8", 3).is_err());
        for cut in [0, 3, 10, 40, ok.len() - 1] {
            assert!(decode_image(&ok[..cut], "mono8", 1).is_err(), "cut {cut}");
        }
        let mut bad = ok.clone();
        bad[0] = 1; // big endian
        assert!(decode_image(&bad, "mono8", 1).is_err());
    }

    #[test]
    fn class_weights_equal_the_closed_form() {
        // Hand-made label set: 6 road pixels, 3 sidewalk, 1 pole, nothing else.
        let mut counts = [0u64; NUM_CLASSES];
        count_classes(&[7, 7, 7, 8, 7, 8, 5, 7, 7, 8], &mut counts);
        assert_eq!(counts[7], 6);
        let w = class_weights(&counts);
        // freq = 0.6, 0.3, 0.1 → 1/freq = 5/3, 10/3, 10 → sum 15 → w = 1/9, 2/9, 2/3.
        assert!((w[7] - 1.0 / 9.0).abs() < 1e-12);
        assert!((w[8] - 2.0 / 9.0).abs() < 1e-12);
        assert!((w[5] - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(
            w.iter().filter(|x| **x == 0.0).count(),
            10,
            "absent classes weigh nothing"
        );
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert_eq!(class_weights(&[0; NUM_CLASSES]), [0.0; NUM_CLASSES]);
    }
}
