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
use latentdrive_sim::{IMAGE_SIZE, LABEL_BYTES, RGB_BYTES};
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
        let bytes = self.buf.get(self.at..self.at + 4).ok_or("truncated")?;
        self.at += 4;
        Ok(u32::from_le_bytes(
            bytes.try_into().map_err(|_| "truncated")?,
        ))
    }

    fn bytes(&mut self, n: usize) -> Result<&'a [u8], String> {
        let out = self.buf.get(self.at..self.at + n).ok_or("truncated")?;
        self.at += n;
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

    /// Writes the statistics record and the summary, and closes the file.
    /// Writes the summary and closes a recording that has no data-set statistics.
    pub fn close(mut self) -> Result<(), DatasetError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        Ok(())
    }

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
    let mcap_err = |source| DatasetError::Mcap {
        path: path.to_path_buf(),
        source,
    };
    let malformed = |topic: &str, sequence: u32, reason: String| DatasetError::Malformed {
        path: path.to_path_buf(),
        topic: topic.to_string(),
        sequence,
        reason,
    };
    let mut rgb: BTreeMap<u32, Vec<u8>> = BTreeMap::new();
    let mut labels: BTreeMap<u32, Vec<u8>> = BTreeMap::new();
    let mut infos: BTreeMap<u32, FrameInfo> = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).map_err(mcap_err)? {
        let m = message.map_err(mcap_err)?;
        let topic = m.channel.topic.as_str();
        match topic {
            TOPIC_RGB => {
                let data = decode_image(&m.data, "rgb8", 3)
                    .map_err(|r| malformed(topic, m.sequence, r))?;
                rgb.insert(m.sequence, data.to_vec());
            }
            TOPIC_LABELS => {
                let data = decode_image(&m.data, "mono8", 1)
                    .map_err(|r| malformed(topic, m.sequence, r))?;
                if let Some(bad) = data.iter().find(|&&id| id as usize >= NUM_CLASSES) {
                    return Err(malformed(
                        topic,
                        m.sequence,
                        format!("class id {bad} out of range"),
                    ));
                }
                labels.insert(m.sequence, data.to_vec());
            }
            TOPIC_INFO => {
                let info: FrameInfo = serde_json::from_slice(&m.data)
                    .map_err(|e| malformed(topic, m.sequence, e.to_string()))?;
                infos.insert(m.sequence, info);
            }
            _ => {}
        }
    }
    let mut stats = None;
    for record in mcap::read::LinearReader::new(&bytes).map_err(mcap_err)? {
        if let mcap::records::Record::Metadata(md) = record.map_err(mcap_err)?
            && md.name == STATS_METADATA
        {
            let json = md.metadata.get("json").map(String::as_str).unwrap_or("");
            stats = Some(
                serde_json::from_str(json)
                    .map_err(|e| malformed(STATS_METADATA, 0, e.to_string()))?,
            );
        }
    }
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
