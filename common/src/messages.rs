//! The JSON messages (readable with stock zenoh tools) that roles consume from each other.
//! Each carries `"v": 1`; receivers check it.

use serde::{Deserialize, Serialize};

/// Version of the JSON messages.
pub const JSON_VERSION: u32 = 1;

/// JSON message failures.
#[derive(Debug, thiserror::Error)]
pub enum JsonError {
    #[error("not valid JSON for this message: {0}")]
    Parse(#[from] serde_json::Error),
    #[error("message version {found}, this build reads {JSON_VERSION}")]
    Version { found: u32 },
    #[error("no status message is published by the {0} role")]
    Role(crate::keys::Role),
    #[error("not a valid CSV row for this record: {0}")]
    Csv(#[from] csv::Error),
}

/// `replay/flow`: the replay service's pace signal, published several times a second.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Flow {
    pub v: u32,
    /// Transitions accepted since the run began: the global environment-step count that
    /// ε's decay follows.
    pub env_steps: u64,
    /// Inserts are ahead of the learner's pace by more than the tolerance: actors should wait.
    pub insert_blocked: bool,
    pub size: usize,
    pub t_ms: u64,
}

/// `episodes/<actor>`: one finished episode (JSON: the record's fields, flattened, beside `v`
/// and the mean lane fractions).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub v: u32,
    #[serde(flatten)]
    pub record: EpisodeRecord,
    /// Mean fraction of the car in the opposing lane (`l`) and off the road (`r`) per step.
    pub mean_l: f64,
    pub mean_r: f64,
}

/// A finished episode as one row of a run's `episodes.csv` (and the body of an
/// [`EpisodeSummary`]). Columns are read by their names in the header, so files with more or
/// reordered columns read too.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub t_ms: u64,
    pub actor: u32,
    pub env: usize,
    pub episode: u64,
    pub track: String,
    pub weather: String,
    pub seed: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: u32,
    pub crashed: bool,
    /// Ended by the step limit, without crashing or leaving the road.
    pub success: bool,
    /// Fraction of steps wholly in the own lane (`l = 0` and `r = 0`).
    pub own_lane_fraction: f64,
    /// Mean |Δsteer| per step.
    pub mean_abs_dsteer: f64,
    pub epsilon: f64,
    pub policy_version: u64,
    /// Environment steps of all actors together when it ended.
    pub env_steps: u64,
}

impl EpisodeRecord {
    /// The row as `episodes.csv` keeps it: fractions to four decimals, the return to three.
    pub fn rounded(&self) -> EpisodeRecord {
        EpisodeRecord {
            ret: round(self.ret, 3),
            own_lane_fraction: round(self.own_lane_fraction, 4),
            mean_abs_dsteer: round(self.mean_abs_dsteer, 4),
            epsilon: round(self.epsilon, 4),
            ..self.clone()
        }
    }
}

/// One row of `<run>/learner/metrics.csv`: one second of learning (means over its updates).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerMetrics {
    pub t_ms: u64,
    pub updates: u64,
    pub updates_per_sec: f64,
    pub loss: f64,
    pub mean_q: f64,
    pub max_q: f64,
    pub policy_lag: f64,
    pub weights_version: u64,
}

fn round(x: f64, decimals: i32) -> f64 {
    let k = 10f64.powi(decimals);
    (x * k).round() / k
}

/// Appends CSV rows of `T` to a file, with the header when the file is new.
pub struct CsvLog<T> {
    writer: csv::Writer<std::fs::File>,
    _row: std::marker::PhantomData<T>,
}

impl<T: Serialize> CsvLog<T> {
    /// Opens `path`: `append` keeps its rows (a resumed run), otherwise it starts over.
    pub fn open(path: &std::path::Path, append: bool) -> std::io::Result<CsvLog<T>> {
        let keep = append && std::fs::metadata(path).is_ok_and(|m| m.len() > 0);
        let file = if keep {
            std::fs::OpenOptions::new().append(true).open(path)?
        } else {
            std::fs::File::create(path)?
        };
        let writer = csv::WriterBuilder::new()
            .has_headers(!keep)
            .from_writer(file);
        Ok(CsvLog {
            writer,
            _row: std::marker::PhantomData,
        })
    }

    /// Writes one row and flushes it to the operating system.
    pub fn push(&mut self, row: &T) -> std::io::Result<()> {
        self.writer.serialize(row).map_err(std::io::Error::other)?;
        self.writer.flush()
    }
}

/// Every row of a CSV file of `T`, by column names; a row that does not read is an error naming
/// its line.
pub fn read_csv<T: for<'de> Deserialize<'de>>(text: &str) -> Result<Vec<T>, JsonError> {
    csv::Reader::from_reader(text.as_bytes())
        .deserialize()
        .collect::<Result<Vec<T>, csv::Error>>()
        .map_err(JsonError::Csv)
}

/// `rows` as a CSV file with a header of their field names (the inverse of [`read_csv`]).
pub fn write_csv<T: Serialize>(rows: &[T]) -> Result<String, JsonError> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for row in rows {
        w.serialize(row).map_err(JsonError::Csv)?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| JsonError::Csv(csv::Error::from(e.into_error())))?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

/// The rows of a CSV file of `T` that read, by column names, and how many did not (a row
/// being written while the file is read, say).
pub fn read_csv_lossy<T: for<'de> Deserialize<'de>>(text: &str) -> (Vec<T>, usize) {
    let mut skipped = 0;
    let rows = csv::Reader::from_reader(text.as_bytes())
        .deserialize()
        .filter_map(|row| row.map_err(|_| skipped += 1).ok())
        .collect();
    (rows, skipped)
}

/// Parses a JSON message and checks its version field `v`.
pub fn parse<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, JsonError> {
    #[derive(Deserialize)]
    struct Versioned {
        v: u32,
    }
    let head: Versioned = serde_json::from_slice(bytes)?;
    if head.v != JSON_VERSION {
        return Err(JsonError::Version { found: head.v });
    }
    Ok(serde_json::from_slice(bytes)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_episode_summary_is_flat_json_readable_by_stock_tools() {
        let text = r#"{"v":1,"t_ms":5,"actor":0,"env":2,"episode":8,"track":"left-turn",
            "weather":"clear","seed":11217,"return":1.998,"length":8,"crashed":true,
            "success":false,"own_lane_fraction":0.625,"mean_abs_dsteer":0.34,"epsilon":0.9,
            "policy_version":0,"env_steps":56,"mean_l":0.1,"mean_r":0.2}"#;
        let e: EpisodeSummary = parse(text.as_bytes()).unwrap();
        assert_eq!((e.record.seed, e.record.ret, e.mean_r), (11217, 1.998, 0.2));
        let back: serde_json::Value = serde_json::to_value(&e).unwrap();
        let want: serde_json::Value = serde_json::from_str(text).unwrap();
        assert_eq!(back, want, "the same flat object");
        let long = EpisodeRecord {
            ret: 1.23456,
            own_lane_fraction: 2.0 / 3.0,
            ..e.record.clone()
        };
        assert_eq!(
            (long.rounded().ret, long.rounded().own_lane_fraction),
            (1.235, 0.6667)
        );
    }

    #[test]
    fn episode_rows_read_by_column_name() {
        // The column order of the runs in results/ (2026-12), with one column added.
        let text = "t_ms,actor,env,episode,track,weather,seed,return,length,crashed,success,own_lane_fraction,mean_abs_dsteer,epsilon,policy_version,env_steps,extra\n\
                    1797365493441,0,2,8589934592,left-turn,clear,11217,1.998,8,true,false,0.6250,0.3429,0.8995,0,56,x\n";
        let rows: Vec<EpisodeRecord> = read_csv(text).unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(
            (rows[0].env_steps, rows[0].success, rows[0].ret),
            (56, false, 1.998)
        );
        assert!(read_csv::<EpisodeRecord>("t_ms,success\n1,maybe\n").is_err());
        let torn = format!("{text}1797365493442,0,2,8589934593,left-tu");
        let (rows, skipped) = read_csv_lossy::<EpisodeRecord>(&torn);
        assert_eq!((rows.len(), skipped), (1, 1));

        let dir = std::env::temp_dir().join(format!("ld-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("episodes.csv");
        let mut row = rows[0].clone();
        {
            let mut log = CsvLog::open(&path, false).unwrap();
            log.push(&row).unwrap();
        }
        row.env_steps = 99;
        CsvLog::open(&path, true).unwrap().push(&row).unwrap();
        let back: Vec<EpisodeRecord> = read_csv(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(
            back.iter().map(|r| r.env_steps).collect::<Vec<_>>(),
            vec![56, 99]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn flow_round_trips_and_versions_are_checked() {
        let f = Flow {
            v: JSON_VERSION,
            env_steps: 10,
            insert_blocked: true,
            size: 5,
            t_ms: 1,
        };
        let bytes = serde_json::to_vec(&f).unwrap();
        assert_eq!(parse::<Flow>(&bytes).unwrap(), f);
        let old = br#"{"v":0,"env_steps":1,"insert_blocked":false,"size":0,"t_ms":0}"#;
        assert!(matches!(
            parse::<Flow>(old),
            Err(JsonError::Version { found: 0 })
        ));
        assert!(parse::<Flow>(b"{not json").is_err());
        assert!(parse::<Flow>(br#"{"v":1}"#).is_err());
    }
}
