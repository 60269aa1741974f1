//! Fuzz targets for every decoder LatentDrive runs on bytes it did not make: wire messages,
//! JSON messages and CSV logs, configuration files, the replay service's snapshot and log, and
//! the MCAP data set.
//!
//! Each target takes any bytes and must return without panicking, hanging or allocating
//! without bound; where a decoder accepts its input, the target also checks a property of what
//! it made (re-encoding is stable, a configuration printed parses back to itself, a restored
//! table is whole).
//!
//! - `scripts/fuzz.sh` runs them under AFL++ (`cargo afl`, stable Rust), starting from
//!   `fuzz/corpus/<target>/`.
//! - `cargo test -p latentdrive-fuzz` replays every committed input through its target (the
//!   corpus and `fuzz/regressions/<target>/`, inputs that once failed), and checks that the
//!   seeds in the corpus are still what [`seeds`] makes from today's formats.
//!
//! In a fuzzing build (`cfg(fuzzing)`) the replay files' CRC32s are not checked, so that
//! mutations reach the decoding behind them.

use latentdrive_common::config::{Config, ReplayConfig};
use latentdrive_common::messages::{self, EpisodeRecord, EpisodeSummary, Flow, LearnerMetrics};
use latentdrive_common::status::RoleStatus;
use latentdrive_common::transition::{SampledTransition, Transition};
use latentdrive_common::wire::{self, Limits, Message};
use latentdrive_replay::persist::{self, Meta};
use std::path::Path;

/// One fuzz target.
pub struct Target {
    /// Its name: the folder of its corpus, the argument of the harness.
    pub name: &'static str,
    /// Runs one input; true when the decoder accepted it (and its properties held).
    pub run: fn(&[u8]) -> bool,
}

/// Every target.
pub const TARGETS: &[Target] = &[
    Target {
        name: "wire",
        run: wire,
    },
    Target {
        name: "messages",
        run: messages,
    },
    Target {
        name: "config",
        run: config,
    },
    Target {
        name: "snapshot",
        run: snapshot,
    },
    Target {
        name: "log",
        run: log,
    },
    Target {
        name: "dataset",
        run: dataset,
    },
];

/// The target of this name.
pub fn target(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

/// Limits as a receiver sets them, smaller than the defaults so that inputs stay fast.
fn limits() -> Limits {
    Limits {
        num_actions: 3,
        max_items: 4096,
        max_bytes: 4 << 20,
    }
}

/// Every wire message (transitions, weights, sample requests and batches, priorities,
/// acknowledgements). A
/// message that decodes re-encodes to bytes that decode to the same message and encode alike.
pub fn wire(data: &[u8]) -> bool {
    let limits = limits();
    let Ok((header, message)) = wire::decode(data, &limits) else {
        return false;
    };
    let encode = |h: &wire::Header, m: &Message| {
        let mut bytes = wire::encode(h.sender, h.sequence, m);
        wire::set_transition_flags(&mut bytes, h.flags);
        bytes
    };
    let again = encode(&header, &message);
    let (header2, message2) = wire::decode(&again, &limits)
        .unwrap_or_else(|e| panic!("a decoded message re-encodes to bytes that fail: {e}"));
    assert_eq!(header, header2);
    assert_eq!(
        encode(&header2, &message2),
        again,
        "re-encoding is not stable"
    );
    // The typed decoders agree with the general one.
    let typed_ok = match message {
        Message::Transitions(_) => wire::decode_transitions(data, &limits).is_ok(),
        Message::Weights(_) => wire::decode_weights(data, &limits).is_ok(),
        Message::SampleRequest(_) => wire::decode_sample_request(data, &limits).is_ok(),
        Message::SampleBatch(_) => wire::decode_sample_batch(data, &limits).is_ok(),
        Message::Priorities(_) => wire::decode_priorities(data, &limits).is_ok(),
        Message::Acks(_) => wire::decode_acks(data, &limits).is_ok(),
    };
    assert!(typed_ok, "the typed decoder refuses what decode accepts");
    true
}

/// The JSON messages roles read from each other (flow, statuses, episodes) and the CSV logs
/// the tools read back (`episodes.csv`, `metrics.csv`).
pub fn messages(data: &[u8]) -> bool {
    let mut accepted = messages::parse::<Flow>(data).is_ok();
    accepted |= messages::parse::<EpisodeSummary>(data).is_ok();
    accepted |= RoleStatus::parse(data).is_ok();
    if let Ok(text) = std::str::from_utf8(data) {
        let episodes = messages::read_csv::<EpisodeRecord>(text);
        accepted |= episodes.is_ok_and(|rows| !rows.is_empty());
        let (rows, skipped) = messages::read_csv_lossy::<LearnerMetrics>(text);
        // CSV ends a record at `\n`, `\r` or `\r\n`: never more records than such pieces.
        let lines = text.split(['\n', '\r']).count();
        assert!(rows.len() + skipped <= lines, "more rows than lines");
        accepted |= !rows.is_empty();
    }
    accepted
}

/// A configuration file. One that is accepted prints (`to_toml`, as saved with checkpoints)
/// to text that parses back to the same configuration.
pub fn config(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else {
        return false;
    };
    let Ok(config) = Config::from_toml(text) else {
        return false;
    };
    let printed = config.to_toml();
    let back = Config::from_toml(&printed)
        .unwrap_or_else(|e| panic!("an accepted configuration prints as one refused: {e}"));
    let mut expected = config;
    expected.net.password.clear();
    // NaN never equals itself; compare what is printed instead.
    assert_eq!(back.to_toml(), expected.to_toml(), "printing is not stable");
    true
}

/// A replay snapshot (`snapshot.bin`). A table restored from one is whole: its size is within
/// its capacity.
pub fn snapshot(data: &[u8]) -> bool {
    let Ok((_, _meta, table)) = persist::decode_snapshot(data) else {
        return false;
    };
    let stats = table.stats();
    assert!(
        stats.size <= stats.capacity,
        "{} > {}",
        stats.size,
        stats.capacity
    );
    true
}

/// A replay log (`wal.bin`) replayed after a snapshot of generation 0 into an empty table.
pub fn log(data: &[u8]) -> bool {
    let cfg = ReplayConfig {
        capacity: 64,
        min_size: 1,
        ..ReplayConfig::default()
    };
    let Ok(mut table) = latentdrive_replay::table::Table::new(cfg) else {
        panic!("the fuzz table's configuration is refused");
    };
    let mut meta = Meta::default();
    match persist::replay_wal(data, 0, &mut table, &mut meta) {
        Ok(persist::Replay::Complete) => {
            assert!(table.stats().size <= 64);
            meta.accepted_batches > 0
        }
        _ => false,
    }
}

/// An MCAP data set. Every frame read holds whole images and class ids in range.
pub fn dataset(data: &[u8]) -> bool {
    let Ok(set) = latentdrive_dataset::parse_dataset(data, Path::new("fuzz.mcap")) else {
        return false;
    };
    for frame in &set.frames {
        assert_eq!(frame.rgb.len(), latentdrive_common::image::RGB_BYTES);
        assert_eq!(frame.labels.len(), latentdrive_common::image::LABEL_BYTES);
        assert!(
            frame
                .labels
                .iter()
                .all(|&c| (c as usize) < latentdrive_common::classes::NUM_CLASSES)
        );
    }
    true
}

/// A transition with recognisable values.
fn transition(k: u32) -> Transition {
    let mut t = Transition::zeroed();
    t.state
        .iter_mut()
        .enumerate()
        .for_each(|(i, x)| *x = i as f32 * 0.01);
    t.next_state
        .iter_mut()
        .enumerate()
        .for_each(|(i, x)| *x = -(i as f32) * 0.02);
    t.action = (k % 3) as u8;
    t.reward = 0.5 * k as f32;
    t.done = k % 2 == 1;
    t.bootstrap_steps = 1;
    t.actor = 7;
    t.episode = 3;
    t.step = k;
    t.policy_version = 2;
    t
}

/// The seed inputs of every target, made from today's formats: `(target, file name, bytes)`.
pub fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    for (name, bytes) in wire_seeds() {
        out.push(("wire", name, bytes));
    }
    for (name, bytes) in message_seeds() {
        out.push(("messages", name, bytes));
    }
    for (name, text) in [
        ("default.toml", include_str!("../../config/default.toml")),
        ("best.toml", include_str!("../../config/best.toml")),
        ("compose.toml", include_str!("../../config/compose.toml")),
    ] {
        out.push(("config", format!("seed-{name}"), text.as_bytes().to_vec()));
    }
    let (snapshot, log) = replay_seeds();
    out.push(("snapshot", "seed-snapshot.bin".into(), snapshot));
    out.push(("log", "seed-wal.bin".into(), log));
    out.push(("dataset", "seed-one-frame.mcap".into(), dataset_seed()));
    out.push(("dataset", "seed-plain.mcap".into(), plain_dataset_seed()));
    out
}

fn wire_seeds() -> Vec<(String, Vec<u8>)> {
    let sampled = SampledTransition {
        key: 41,
        probability: 0.25,
        weight: 1.0,
        transition: transition(1),
    };
    let messages = [
        (
            "transitions",
            Message::Transitions(wire::TransitionBatch {
                transitions: vec![transition(0), transition(1)],
            }),
        ),
        (
            "weights",
            Message::Weights(wire::WeightsMsg {
                version: 3,
                updates: 768,
                num_actions: 3,
                safetensors: b"{\"__metadata__\":{}}".to_vec(),
            }),
        ),
        (
            "sample-request",
            Message::SampleRequest(wire::SampleRequest {
                request_id: 9,
                batch_size: 512,
            }),
        ),
        (
            "sample-batch",
            Message::SampleBatch(wire::SampleBatch {
                request_id: 9,
                items: vec![sampled],
            }),
        ),
        (
            "priorities",
            Message::Priorities(wire::PriorityUpdate {
                updates: vec![(41, 0.5), (42, 2.0)],
            }),
        ),
        (
            "acks",
            Message::Acks(wire::AckBatch {
                incarnation: 5,
                acks: vec![wire::Ack {
                    actor: 7,
                    received: 12,
                    durable: 11,
                }],
            }),
        ),
    ];
    messages
        .into_iter()
        .map(|(name, m)| (format!("seed-{name}.bin"), wire::encode(7, 12, &m)))
        .collect()
}

fn message_seeds() -> Vec<(String, Vec<u8>)> {
    use latentdrive_common::status::{ActorStatus, LearnerStatus};
    let flow = Flow {
        v: messages::JSON_VERSION,
        env_steps: 1200,
        insert_blocked: false,
        size: 900,
        t_ms: 5,
    };
    let record = EpisodeRecord {
        t_ms: 100,
        actor: 1,
        env: 0,
        episode: 4,
        track: "right-turn".into(),
        weather: "clear".into(),
        seed: 9,
        ret: 12.5,
        length: 300,
        crashed: false,
        success: true,
        own_lane_fraction: 0.9,
        mean_abs_dsteer: 0.01,
        epsilon: 0.1,
        policy_version: 3,
        env_steps: 4000,
    };
    let summary = EpisodeSummary {
        v: messages::JSON_VERSION,
        record: record.clone(),
        mean_l: 0.0,
        mean_r: 0.01,
    };
    let metrics = LearnerMetrics {
        t_ms: 1000,
        updates: 40,
        updates_per_sec: 40.0,
        loss: 0.5,
        mean_q: 1.0,
        max_q: 2.0,
        policy_lag: 1.5,
        weights_version: 1,
    };
    let mut out = vec![
        ("seed-flow.json".to_string(), json(&flow)),
        ("seed-episode.json".to_string(), json(&summary)),
        (
            "seed-actor-status.json".to_string(),
            json(&ActorStatus::new(3, 8)),
        ),
        (
            "seed-learner-status.json".to_string(),
            json(&LearnerStatus::new("0")),
        ),
    ];
    out.push(("seed-episodes.csv".into(), csv_of(&[record])));
    out.push(("seed-metrics.csv".into(), csv_of(&[metrics])));
    out
}

fn json<T: serde::Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec(value).expect("a seed serializes")
}

fn csv_of<T: serde::Serialize>(rows: &[T]) -> Vec<u8> {
    let dir = temp_dir("csv");
    let path = dir.join("rows.csv");
    {
        let mut log = messages::CsvLog::open(&path, false).expect("seed csv");
        rows.iter().for_each(|r| log.push(r).expect("seed csv row"));
    }
    let bytes = std::fs::read(&path).expect("seed csv");
    let _ = std::fs::remove_dir_all(&dir);
    bytes
}

/// A snapshot of a table of three transitions, and a log of two batches after it.
fn replay_seeds() -> (Vec<u8>, Vec<u8>) {
    let dir = temp_dir("replay");
    let cfg = ReplayConfig {
        capacity: 8,
        min_size: 1,
        ..ReplayConfig::default()
    };
    let (mut durable, mut table, mut meta) =
        persist::Durable::open(&dir, cfg.clone()).expect("seed replay dir");
    let batch = [transition(0), transition(1), transition(2)];
    durable.record_batch(7, 1, &batch).expect("seed log");
    table.insert_batch(&batch);
    meta.record(7, 1, batch.len());
    durable.snapshot(&table, &meta).expect("seed snapshot");
    let snapshot = std::fs::read(dir.join(persist::SNAPSHOT_FILE)).expect("seed snapshot");
    drop(durable);
    // A log of generation 0 (what the `log` target replays after): a fresh directory.
    let dir2 = temp_dir("replay-log");
    let (mut durable, _, _) = persist::Durable::open(&dir2, cfg).expect("seed replay dir");
    durable.record_batch(7, 1, &batch[..1]).expect("seed log");
    durable.record_batch(8, 1, &batch[1..]).expect("seed log");
    drop(durable);
    let log = std::fs::read(dir2.join(persist::WAL_FILE)).expect("seed log");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir2);
    (snapshot, log)
}

/// A data set of one frame.
fn dataset_seed() -> Vec<u8> {
    use latentdrive_common::config::{TrackKind, Weather};
    use latentdrive_common::image::{LABEL_BYTES, RGB_BYTES};
    use latentdrive_dataset::{DatasetStats, DatasetWriter, FrameInfo};
    let dir = temp_dir("dataset");
    let path = dir.join("one.mcap");
    let mut w = DatasetWriter::create(&path).expect("seed data set");
    let info = FrameInfo {
        track: TrackKind::ALL[0],
        weather: Weather::ALL[0],
        seed: 1,
        episode: 0,
        step: 0,
    };
    let rgb: Vec<u8> = (0..RGB_BYTES).map(|i| (i % 251) as u8).collect();
    let labels: Vec<u8> = (0..LABEL_BYTES).map(|i| (i % 13) as u8).collect();
    w.write(&info, &rgb, &labels).expect("seed frame");
    let mut counts = [0u64; latentdrive_common::classes::NUM_CLASSES];
    latentdrive_dataset::count_classes(&labels, &mut counts);
    w.finish(&DatasetStats::from_counts(counts, 1, 1, vec![]))
        .expect("seed data set");
    let bytes = std::fs::read(&path).expect("seed data set");
    let _ = std::fs::remove_dir_all(&dir);
    bytes
}

/// A data set of one frame as another tool may write it: no compression, no chunks, no
/// summary, so that mutations reach the records rather than a checksum or a compressor.
fn plain_dataset_seed() -> Vec<u8> {
    use latentdrive_common::image::{LABEL_BYTES, RGB_BYTES};
    use latentdrive_dataset::{TOPIC_INFO, TOPIC_LABELS, TOPIC_RGB, encode_image};
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .use_chunks(false)
            .emit_summary_records(false)
            .emit_summary_offsets(false)
            .create(&mut buf)
            .expect("seed mcap");
        let none = std::collections::BTreeMap::new();
        let image = w.add_schema("Image", "ros2msg", b"").expect("seed mcap");
        let info = w.add_schema("Info", "jsonschema", b"").expect("seed mcap");
        let rgb = w
            .add_channel(image, TOPIC_RGB, "cdr", &none)
            .expect("seed mcap");
        let labels = w
            .add_channel(image, TOPIC_LABELS, "cdr", &none)
            .expect("seed mcap");
        let json = w
            .add_channel(info, TOPIC_INFO, "json", &none)
            .expect("seed mcap");
        let info_json =
            br#"{"track":"right-turn","weather":"night","seed":2,"episode":1,"step":5}"#;
        for (channel, data) in [
            (rgb, encode_image(0, "rgb8", 3, &vec![9u8; RGB_BYTES])),
            (labels, encode_image(0, "mono8", 1, &vec![4u8; LABEL_BYTES])),
            (json, info_json.to_vec()),
        ] {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: 0,
                log_time: 0,
                publish_time: 0,
            };
            w.write_to_known_channel(&header, &data).expect("seed mcap");
        }
        w.finish().expect("seed mcap");
    }
    buf.into_inner()
}

fn temp_dir(what: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "latentdrive-fuzz-seed-{what}-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    dir
}
