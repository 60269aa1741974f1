//! Durability, so that a killed replay service loses no accepted batch: every accepted batch is
//! appended to a write-ahead log before it enters the table, and from time to time the whole
//! table is written as a snapshot, after which the log starts over.
//!
//! A snapshot is taken in two halves so that serving never waits for the disk:
//! [`Durable::begin_snapshot`] (on the serving thread) turns the log over to a new generation at
//! once and copies the table into a [`SnapshotJob`]; the job is written, synced and renamed into
//! place elsewhere ([`SnapshotWriter`], a thread of its own) while new batches go to the new log.
//! Until it is on disk the previous log (`wal.prev.bin`) is kept, and recovery replays both.
//! A job that fails (a full disk) is kept and tried again; nothing on disk changes meanwhile.
//!
//! If appending to the log fails, the service keeps accepting and serving (the table is in
//! memory), stops appending (the log stays a whole prefix of what was accepted), counts the
//! batches that are not on disk ([`Durable::unlogged_batches`]), and durability is back once a
//! snapshot begun after the failure is written.
//!
//! This module is the table's checkpointer (as Reverb passes one to its server): the table
//! knows nothing of files, and hands its configuration, counters and items over
//! ([`Table::counters`], [`Table::ring`]) to be written, and is rebuilt from them
//! ([`Table::restore`]).
//!
//! Files in the service's directory (all numbers little-endian; every transition is the wire
//! format's one 544-byte record, `latentdrive_common::wire::put_transition`):
//! - `snapshot.bin` (version [`SNAPSHOT_VERSION`]): sealed (magic, version, CRC32 of the body)
//!   `generation u64`, `meta length u32`, the [`Meta`] (JSON), `config length u32`, the table's
//!   `[replay]` configuration (JSON), its [`Counters`] (ten u64/f64), `count u64`, then `count`
//!   × (`key u64`, `priority f64`, transition record) in ring order. Written to
//!   `snapshot.bin.tmp`, synced and renamed over, so it is always a whole snapshot.
//! - `wal.bin` (version [`WAL_VERSION`]): a header (magic, version, generation), then one record
//!   per accepted batch: payload length (u32), CRC32 of the payload (u32), payload (actor u32,
//!   sequence u64, count u32, the transition records).
//! - `wal.prev.bin`: the log a snapshot being written replaces (same format); removed once that
//!   snapshot is in place. `wal.next.bin` is the new log while it is being created.
//!
//! A file of another version (version 1 stored transitions in a record of its own, 535 bytes
//! in another field order) is refused with an error naming its version, never read as garbage.
//!
//! Each snapshot bumps a generation number, stored in the snapshot and in the header of the log
//! it starts. A log older than the snapshot holds batches the snapshot already has (the process
//! died after the snapshot was renamed into place, before the old log was removed) and is not
//! replayed. A previous log of the snapshot's generation means the process died while a
//! snapshot was being written: it is replayed, then the log after it, and recovery writes a
//! snapshot of the whole before it goes on.
//!
//! The log records data, not sampling: after a restart every accepted transition is back, while
//! priorities updated and samples counted since the last snapshot revert to its values, and
//! transitions replayed from the log get the largest priority of the snapshot.

use crate::table::{Counters, Item, RestoreError, Table};
use latentdrive_common::config::{self, ConfigError, ReplayConfig};
use latentdrive_common::transition::Transition;
use latentdrive_common::wire::{self, TRANSITION_BYTES};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc;

/// Why state could not be saved or restored.
#[derive(Debug, thiserror::Error)]
pub enum PersistError {
    /// A file operation failed.
    #[error("{}: {error}", path.display())]
    Io { path: PathBuf, error: io::Error },
    /// A file's content could not be used; says which file.
    #[error("{}: {error}", path.display())]
    File {
        path: PathBuf,
        error: Box<PersistError>,
    },
    /// Truncated, corrupted or inconsistent bytes.
    #[error("{0}")]
    Corrupt(String),
    /// Written by a newer (or older) format.
    #[error("unsupported {what} format version {found} (this build reads version {supported})")]
    UnsupportedVersion {
        what: &'static str,
        found: u32,
        supported: u32,
    },
    /// The table configuration given to [`Durable::open`] is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A snapshot whose table cannot be rebuilt.
    #[error("snapshot's table: {0}")]
    Restore(#[from] RestoreError),
    /// A batch too large for one log record.
    #[error("a batch of {0} transitions does not fit in one log record")]
    BatchTooLarge(usize),
    /// A snapshot was begun while the previous one is not yet on disk.
    #[error("a snapshot is still being written")]
    SnapshotPending,
    /// Appending stopped after a failure; a snapshot brings it back.
    #[error("the log is suspended since an append failed ({0} batches not on disk)")]
    Suspended(u64),
}

/// What the service has accepted, kept next to the table in each snapshot and rebuilt from the
/// log on recovery.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Meta {
    /// The sequence number of the last batch accepted from each actor.
    pub last_sequence: BTreeMap<u32, u64>,
    /// Batches accepted.
    pub accepted_batches: u64,
    /// Transitions accepted.
    pub accepted_transitions: u64,
}

impl Meta {
    /// Counts an accepted batch of `count` transitions, number `sequence` of `actor`.
    pub fn record(&mut self, actor: u32, sequence: u64, count: usize) {
        self.last_sequence.insert(actor, sequence);
        self.accepted_batches += 1;
        self.accepted_transitions += count as u64;
    }
}

/// The write-ahead log and snapshots of one replay table, in one directory.
#[derive(Debug)]
pub struct Durable {
    dir: PathBuf,
    wal: File,
    wal_len: u64,
    /// The current log's generation.
    generation: u64,
    /// From turning the log over until that snapshot is on disk: the previous log is needed.
    rotated: bool,
    /// Batches accepted but not appended (the log failed), since the directory was opened...
    unlogged: u64,
    /// ... and how many of them a snapshot on disk holds.
    covered: u64,
}

/// The table, copied for a snapshot that is written away from the serving thread
/// ([`Durable::begin_snapshot`]). It can be written again after a failure.
#[derive(Debug)]
pub struct SnapshotJob {
    dir: PathBuf,
    generation: u64,
    parts: TableParts,
    /// [`Durable`]'s count of unlogged batches when it was copied: all of them are in it.
    covers_unlogged: u64,
    /// The log it replaces, closed by the writer once it is removed: closing a file can wait
    /// for its write-back, and serving must not.
    retired_log: Option<File>,
}

/// What a snapshot holds, copied out of the table (a plain copy: the encoding is the writer's).
#[derive(Debug)]
struct TableParts {
    meta: Meta,
    config: ReplayConfig,
    counters: Counters,
    ring: Vec<Item>,
}

impl TableParts {
    fn of(table: &Table, meta: &Meta) -> TableParts {
        TableParts::into(table, meta, Vec::new())
    }

    /// The parts, the items copied into `spare` (a buffer of an earlier copy, whose pages are
    /// already mapped: copying into fresh memory costs a page fault every 4 kB).
    fn into(table: &Table, meta: &Meta, mut spare: Vec<Item>) -> TableParts {
        spare.clear();
        spare.extend_from_slice(table.ring());
        TableParts {
            meta: meta.clone(),
            config: table.config().clone(),
            counters: table.counters(),
            ring: spare,
        }
    }
}

impl Durable {
    /// Opens (creating if needed) the directory and recovers what was accepted: the snapshot if
    /// there is one, then every batch of the log after it, inserted in order into the table (so
    /// the capacity removes the oldest as it did before) and counted in the [`Meta`]. A record
    /// cut short at the end of the log (the process died while writing it) is dropped and cut
    /// off the file; any other damage is an error naming the file.
    ///
    /// A new table is built from `cfg`. A restored table keeps its seed and takes `cfg` (see
    /// [`Table::reconfigure`]).
    pub fn open(dir: &Path, cfg: ReplayConfig) -> Result<(Durable, Table, Meta), PersistError> {
        fs::create_dir_all(dir).map_err(io_error(dir))?;
        let snapshot_path = dir.join(SNAPSHOT_FILE);
        let (mut table, mut meta, generation) = match read_if_exists(&snapshot_path)? {
            Some(bytes) => {
                let (generation, meta, mut table) =
                    decode_snapshot(&bytes).map_err(in_file(&snapshot_path))?;
                table.reconfigure(cfg)?;
                (table, meta, generation)
            }
            None => (Table::new(cfg)?, Meta::default(), 0),
        };
        remove_if_exists(&dir.join(WAL_NEXT_FILE))?;
        // A snapshot was being written when the process died: its log comes first.
        let prev_path = dir.join(WAL_PREV_FILE);
        let mut expect = generation;
        if let Some(log) = read_if_exists(&prev_path)? {
            match replay_wal(&log, generation, &mut table, &mut meta)
                .map_err(in_file(&prev_path))?
            {
                Replay::Restart => remove_if_exists(&prev_path)?,
                Replay::Complete | Replay::TornAt(_) => expect = generation + 1,
            }
        }
        let (wal, wal_len) = open_wal(&dir.join(WAL_FILE), expect, &mut table, &mut meta)?;
        let mut durable = Durable {
            dir: dir.to_path_buf(),
            wal,
            wal_len,
            generation: expect,
            rotated: false,
            unlogged: 0,
            covered: 0,
        };
        if expect > generation {
            tracing::info!(dir = %dir.display(), "recovered an unfinished snapshot's two logs");
            durable.snapshot_in_place(&table, &meta)?;
        }
        Ok((durable, table, meta))
    }

    /// Appends an accepted batch to the log and hands it to the operating system (no fsync: a
    /// killed process keeps what the OS has). Call it before inserting the batch into the table.
    /// On failure the log is cut back to its last whole record.
    pub fn record_batch(
        &mut self,
        actor: u32,
        sequence: u64,
        batch: &[Transition],
    ) -> Result<(), PersistError> {
        if self.unlogged_batches() > 0 {
            self.unlogged += 1;
            return Err(PersistError::Suspended(self.unlogged_batches()));
        }
        let payload_len = u32::try_from(RECORD_FIXED_LEN + batch.len() * TRANSITION_BYTES)
            .map_err(|_| PersistError::BatchTooLarge(batch.len()))?;
        let mut payload = Vec::with_capacity(payload_len as usize);
        payload.extend_from_slice(&actor.to_le_bytes());
        payload.extend_from_slice(&sequence.to_le_bytes());
        payload.extend_from_slice(&(batch.len() as u32).to_le_bytes());
        for transition in batch {
            wire::put_transition(&mut payload, transition);
        }
        let mut record = Vec::with_capacity(RECORD_HEADER_LEN + payload.len());
        record.extend_from_slice(&payload_len.to_le_bytes());
        record.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        record.extend_from_slice(&payload);
        let path = self.dir.join(WAL_FILE);
        if let Err(error) = self.wal.write_all(&record).and_then(|()| self.wal.flush()) {
            // Best effort: a half-written record followed by whole ones would read as corrupt.
            let _ = self.wal.set_len(self.wal_len);
            self.unlogged += 1;
            return Err(PersistError::Io { path, error });
        }
        self.wal_len += record.len() as u64;
        Ok(())
    }

    /// Writes a snapshot of `table` and `meta` here and now: [`Durable::begin_snapshot`], then
    /// [`SnapshotJob::write`]; returns its size in bytes. `table` must hold every batch
    /// accepted so far. After a failure the job is lost and the next snapshot must be taken with
    /// [`Durable::snapshot_in_place`] (as recovery does).
    pub fn snapshot(&mut self, table: &Table, meta: &Meta) -> Result<u64, PersistError> {
        let job = self.begin_snapshot(table, meta)?;
        let bytes = job.write()?;
        self.snapshot_written(&job);
        Ok(bytes)
    }

    /// The serving thread's half of a snapshot: turns the log over to the next generation (the
    /// current one becomes `wal.prev.bin`) and copies `table` and `meta` (which must hold every
    /// batch accepted so far) into a job to be written elsewhere. Refused while the previous
    /// job is not written ([`PersistError::SnapshotPending`]); on any other error nothing has
    /// changed and it can be tried again.
    pub fn begin_snapshot(
        &mut self,
        table: &Table,
        meta: &Meta,
    ) -> Result<SnapshotJob, PersistError> {
        self.begin_snapshot_into(table, meta, Vec::new())
    }

    /// [`Durable::begin_snapshot`], the table copied into `spare` (from
    /// [`SnapshotJob::into_spare`] of an earlier job), which makes the copy quicker.
    pub fn begin_snapshot_into(
        &mut self,
        table: &Table,
        meta: &Meta,
        spare: Vec<Item>,
    ) -> Result<SnapshotJob, PersistError> {
        if self.rotated {
            return Err(PersistError::SnapshotPending);
        }
        let generation = self.generation + 1;
        let (next_path, wal_path) = (self.dir.join(WAL_NEXT_FILE), self.dir.join(WAL_FILE));
        let next = create_wal(&next_path, generation).inspect_err(|_| {
            let _ = fs::remove_file(&next_path);
        })?;
        let prev_path = self.dir.join(WAL_PREV_FILE);
        fs::rename(&wal_path, &prev_path).map_err(io_error(&prev_path))?;
        if let Err(error) = fs::rename(&next_path, &wal_path) {
            let _ = fs::rename(&prev_path, &wal_path);
            return Err(PersistError::Io {
                path: wal_path,
                error,
            });
        }
        let retired_log = std::mem::replace(&mut self.wal, next);
        self.wal_len = WAL_HEADER_LEN as u64;
        self.generation = generation;
        self.rotated = true;
        Ok(SnapshotJob {
            dir: self.dir.clone(),
            generation,
            parts: TableParts::into(table, meta, spare),
            covers_unlogged: self.unlogged,
            retired_log: Some(retired_log),
        })
    }

    /// Records that `job` (from this directory's last [`Durable::begin_snapshot`]) is on disk:
    /// the previous log is gone, and the batches it holds are durable.
    pub fn snapshot_written(&mut self, job: &SnapshotJob) {
        if job.generation == self.generation {
            self.rotated = false;
            self.covered = self.covered.max(job.covers_unlogged);
        }
    }

    /// Writes a snapshot of `table` and `meta` on this thread without turning the log over:
    /// the snapshot gets the next generation and the log (and any previous one) is started
    /// over after it is in place. For recovery, and after a snapshot was lost.
    pub fn snapshot_in_place(&mut self, table: &Table, meta: &Meta) -> Result<u64, PersistError> {
        let generation = self.generation + 1;
        let job = SnapshotJob {
            dir: self.dir.clone(),
            generation,
            parts: TableParts::of(table, meta),
            covers_unlogged: self.unlogged,
            retired_log: None,
        };
        let bytes = job.write()?;
        self.wal = create_wal(&self.dir.join(WAL_FILE), generation)?;
        self.wal_len = WAL_HEADER_LEN as u64;
        self.generation = generation;
        self.rotated = false;
        self.covered = job.covers_unlogged;
        Ok(bytes)
    }

    /// Accepted batches that are in no log and no snapshot (appending failed): 0 while every
    /// accepted batch would survive a crash.
    pub fn unlogged_batches(&self) -> u64 {
        self.unlogged - self.covered
    }

    /// Whether a snapshot is begun and not yet written.
    pub fn snapshot_pending(&self) -> bool {
        self.rotated
    }

    /// Makes every append to the current log fail, as a full disk would (the log is reopened
    /// read-only). For tests of what follows.
    #[cfg(test)]
    pub(crate) fn break_log(&mut self) {
        self.wal = File::open(self.dir.join(WAL_FILE)).expect("the log is there");
    }

    /// Size of the log in bytes (to decide when a snapshot is due).
    pub fn wal_bytes(&self) -> u64 {
        self.wal_len
    }
}

impl SnapshotJob {
    /// Writes the snapshot atomically (temporary file, fsync, rename) and removes the log it
    /// replaces; returns its size in bytes. On failure the temporary file is removed, the
    /// snapshot in place is untouched, and the job can be written again.
    pub fn write(&self) -> Result<u64, PersistError> {
        let tmp_path = self.dir.join(SNAPSHOT_TMP_FILE);
        let body = encode_snapshot_body(self.generation, &self.parts);
        let mut head = Vec::with_capacity(SEAL_LEN);
        head.extend_from_slice(SNAPSHOT_MAGIC);
        head.extend_from_slice(&SNAPSHOT_VERSION.to_le_bytes());
        head.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        let written = File::create(&tmp_path).and_then(|mut tmp| {
            tmp.write_all(&head)?;
            tmp.write_all(&body)?;
            tmp.sync_all()
        });
        if let Err(error) = written {
            // A full disk: give the space back at once.
            let _ = fs::remove_file(&tmp_path);
            return Err(PersistError::Io {
                path: tmp_path,
                error,
            });
        }
        let snapshot_path = self.dir.join(SNAPSHOT_FILE);
        fs::rename(&tmp_path, &snapshot_path).map_err(io_error(&snapshot_path))?;
        // Stale now (older than the snapshot); recovery would skip it if this fails.
        if let Err(error) = remove_if_exists(&self.dir.join(WAL_PREV_FILE)) {
            tracing::warn!(%error, "could not remove the previous log");
        }
        Ok((SEAL_LEN + body.len()) as u64)
    }

    /// The job's copy of the items, to copy the next snapshot into.
    pub fn into_spare(self) -> Vec<Item> {
        self.parts.ring
    }
}

/// What a [`SnapshotWriter`] hands back: the job, how writing it went, and how long it took.
pub type WrittenSnapshot = (SnapshotJob, Result<u64, PersistError>, std::time::Duration);

/// A thread that writes snapshot jobs one after another, so that the serving thread never
/// waits for the disk. Dropping it waits for the job in hand.
pub struct SnapshotWriter {
    jobs: Option<mpsc::Sender<SnapshotJob>>,
    done: mpsc::Receiver<WrittenSnapshot>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SnapshotWriter {
    pub fn spawn() -> io::Result<SnapshotWriter> {
        let (jobs, inbox) = mpsc::channel::<SnapshotJob>();
        let (outbox, done) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("snapshot-writer".into())
            .spawn(move || {
                yield_to_serving();
                for mut job in inbox {
                    let start = std::time::Instant::now();
                    let result = job.write();
                    // Closed once the snapshot is in place and the old log removed.
                    drop(job.retired_log.take());
                    if outbox.send((job, result, start.elapsed())).is_err() {
                        break;
                    }
                }
            })?;
        Ok(SnapshotWriter {
            jobs: Some(jobs),
            done,
            thread: Some(thread),
        })
    }

    /// Hands a job over; it comes back from [`SnapshotWriter::finished`] once written.
    pub fn submit(&self, job: SnapshotJob) {
        if let Some(jobs) = &self.jobs {
            // The thread only ends when this sender is dropped.
            let _ = jobs.send(job);
        }
    }

    /// A job written (or failed) since the last call, waiting up to `wait` for one.
    pub fn finished(&self, wait: std::time::Duration) -> Option<WrittenSnapshot> {
        if wait.is_zero() {
            self.done.try_recv().ok()
        } else {
            self.done.recv_timeout(wait).ok()
        }
    }
}

/// Lowers the calling thread's priority (nice +10) so that the serving thread, which shares the
/// cores, runs first: a snapshot may take longer, sampling should not notice it.
fn yield_to_serving() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain system calls on the calling thread, with no pointers.
        let result = unsafe {
            let tid = libc::gettid();
            libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 10)
        };
        if result != 0 {
            tracing::debug!("the snapshot writer keeps its priority");
        }
    }
}

impl Drop for SnapshotWriter {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The snapshot file in the service's directory.
pub const SNAPSHOT_FILE: &str = "snapshot.bin";
const SNAPSHOT_TMP_FILE: &str = "snapshot.bin.tmp";
const SNAPSHOT_MAGIC: &[u8; 8] = b"LDRSNAP\0";
/// Version of the snapshot format (2: the wire's transition record, the table inside).
pub const SNAPSHOT_VERSION: u32 = 2;
/// The write-ahead log in the service's directory.
pub const WAL_FILE: &str = "wal.bin";
/// The log before the last turnover, until the snapshot that replaces it is in place.
pub const WAL_PREV_FILE: &str = "wal.prev.bin";
/// The next log while it is created.
const WAL_NEXT_FILE: &str = "wal.next.bin";
const WAL_MAGIC: &[u8; 8] = b"LDRWAL\0\0";
/// Version of the log format (2: the wire's transition record).
pub const WAL_VERSION: u32 = 2;
/// Magic, version, generation.
const WAL_HEADER_LEN: usize = 8 + 4 + 8;
/// Payload length and CRC32.
const RECORD_HEADER_LEN: usize = 4 + 4;
/// Actor, sequence and count at the start of each payload.
const RECORD_FIXED_LEN: usize = 4 + 8 + 4;

/// Snapshot file: sealed generation, meta, configuration, counters and items (module docs).
#[cfg(test)]
fn encode_snapshot(generation: u64, meta: &Meta, table: &Table) -> Vec<u8> {
    seal(
        SNAPSHOT_MAGIC,
        SNAPSHOT_VERSION,
        &encode_snapshot_body(generation, &TableParts::of(table, meta)),
    )
}

/// The body of a snapshot file (before [`seal`]).
fn encode_snapshot_body(generation: u64, parts: &TableParts) -> Vec<u8> {
    let meta =
        serde_json::to_vec(&parts.meta).expect("integers and a map with integer keys serialize");
    let cfg = serde_json::to_vec(&parts.config).expect("a configuration of numbers serializes");
    let ring = &parts.ring;
    let mut body = Vec::with_capacity(128 + meta.len() + cfg.len() + ring.len() * ITEM_BYTES);
    body.extend_from_slice(&generation.to_le_bytes());
    for json in [&meta, &cfg] {
        body.extend_from_slice(&(json.len() as u32).to_le_bytes());
        body.extend_from_slice(json);
    }
    let c = &parts.counters;
    for n in [
        c.seed,
        c.next_key,
        c.inserts,
        c.samples,
        c.sampled_batches,
        c.evictions,
        c.stale_priority_updates,
        c.non_finite_priorities,
    ] {
        body.extend_from_slice(&n.to_le_bytes());
    }
    body.extend_from_slice(&c.max_priority.to_le_bytes());
    body.extend_from_slice(&(c.oldest as u64).to_le_bytes());
    body.extend_from_slice(&(ring.len() as u64).to_le_bytes());
    for item in ring {
        body.extend_from_slice(&item.key.to_le_bytes());
        body.extend_from_slice(&item.priority.to_le_bytes());
        wire::put_transition(&mut body, &item.transition);
    }
    body
}

/// Bytes of one item in a snapshot: key, priority, transition record.
const ITEM_BYTES: usize = 8 + 8 + TRANSITION_BYTES;

/// Decodes the bytes of a `snapshot.bin`: its generation, meta and table. Any damage is an
/// error, never a panic (the fuzzer's `snapshot` target holds it to that).
pub fn decode_snapshot(bytes: &[u8]) -> Result<(u64, Meta, Table), PersistError> {
    let mut r = Reader::new(open_sealed(
        bytes,
        SNAPSHOT_MAGIC,
        SNAPSHOT_VERSION,
        "snapshot",
    )?);
    let generation = r.u64("generation")?;
    let meta_len = r.u32("meta length")? as usize;
    let meta = serde_json::from_slice(r.take(meta_len, "meta")?)
        .map_err(|e| PersistError::Corrupt(format!("snapshot meta: {e}")))?;
    let cfg_len = r.u32("configuration length")? as usize;
    // A snapshot of an earlier version may lack keys added since: they take their defaults.
    let cfg: ReplayConfig = serde_json::from_slice(r.take(cfg_len, "configuration")?)
        .and_then(config::section_from_json)
        .map_err(|e| PersistError::Corrupt(format!("snapshot configuration: {e}")))?;
    let counters = Counters {
        seed: r.u64("seed")?,
        next_key: r.u64("next key")?,
        inserts: r.u64("inserts")?,
        samples: r.u64("samples")?,
        sampled_batches: r.u64("sampled batches")?,
        evictions: r.u64("evictions")?,
        stale_priority_updates: r.u64("stale priority updates")?,
        non_finite_priorities: r.u64("non-finite priorities")?,
        max_priority: r.f64("max priority")?,
        oldest: usize::try_from(r.u64("oldest position")?).unwrap_or(usize::MAX),
    };
    let count = r.u64("item count")?;
    // Checked against the bytes present before anything is allocated.
    if count.checked_mul(ITEM_BYTES as u64) != Some(r.remaining() as u64) {
        return Err(PersistError::Corrupt(format!(
            "snapshot declares {count} items in {} bytes",
            r.remaining()
        )));
    }
    let mut ring = Vec::with_capacity(count as usize);
    for _ in 0..count {
        let key = r.u64("item key")?;
        let priority = r.f64("item priority")?;
        let transition = r.transition()?;
        ring.push(Item {
            key,
            priority,
            transition,
        });
    }
    r.finish("snapshot")?;
    let table = Table::restore(cfg, counters, ring)?;
    Ok((generation, meta, table))
}

/// How replaying a log ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Replay {
    /// Every record was replayed.
    Complete,
    /// The records before this offset were replayed; the rest is a torn last record.
    TornAt(usize),
    /// The log holds nothing to replay (missing, torn header, or older than the snapshot) and
    /// must be started over.
    Restart,
}

/// Replays the records of `log` (the bytes of a `wal.bin`) that follow a snapshot of
/// `generation` into `table` and `meta`. Any damage is an error or a torn tail, never a panic
/// (the fuzzer's `log` target holds it to that).
pub fn replay_wal(
    log: &[u8],
    generation: u64,
    table: &mut Table,
    meta: &mut Meta,
) -> Result<Replay, PersistError> {
    if log.len() < WAL_HEADER_LEN {
        return Ok(Replay::Restart);
    }
    let mut r = Reader::new(log);
    if r.take(WAL_MAGIC.len(), "magic")? != WAL_MAGIC {
        return Err(PersistError::Corrupt(
            "not a LatentDrive replay log (bad magic)".into(),
        ));
    }
    let version = r.u32("version")?;
    if version != WAL_VERSION {
        return Err(PersistError::UnsupportedVersion {
            what: "replay log",
            found: version,
            supported: WAL_VERSION,
        });
    }
    let log_generation = r.u64("generation")?;
    if log_generation < generation {
        tracing::info!(
            log_generation,
            generation,
            "the log predates the snapshot, which holds its batches"
        );
        return Ok(Replay::Restart);
    }
    if log_generation > generation {
        return Err(PersistError::Corrupt(format!(
            "log of generation {log_generation} is newer than the snapshot (generation {generation}): snapshot missing?"
        )));
    }
    while r.remaining() > 0 {
        let start = r.position();
        if r.remaining() < RECORD_HEADER_LEN {
            return Ok(Replay::TornAt(start));
        }
        let len = r.u32("record length")? as usize;
        let crc = r.u32("record checksum")?;
        // A payload is 16 bytes and whole transitions: a damaged length almost never fits that,
        // so it is not mistaken for a torn tail.
        if len < RECORD_FIXED_LEN || !(len - RECORD_FIXED_LEN).is_multiple_of(TRANSITION_BYTES) {
            return Err(PersistError::Corrupt(format!(
                "record at byte {start}: impossible length {len}"
            )));
        }
        if r.remaining() < len {
            return Ok(Replay::TornAt(start));
        }
        let payload = r.take(len, "record")?;
        if checksum_fails(payload, crc) {
            return Err(PersistError::Corrupt(format!(
                "record at byte {start}: checksum mismatch"
            )));
        }
        let mut p = Reader::new(payload);
        let actor = p.u32("actor")?;
        let sequence = p.u64("sequence")?;
        let count = p.u32("count")? as usize;
        if count * TRANSITION_BYTES != p.remaining() {
            return Err(PersistError::Corrupt(format!(
                "record at byte {start}: count {count} does not match its length"
            )));
        }
        let batch = (0..count)
            .map(|_| p.transition())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| PersistError::Corrupt(format!("record at byte {start}: {e}")))?;
        table.insert_batch(&batch);
        meta.record(actor, sequence, count);
    }
    Ok(Replay::Complete)
}

/// Writes the header of a log of `generation` to a new, empty log file.
fn write_header(wal: &mut File, generation: u64) -> io::Result<()> {
    let mut header = Vec::with_capacity(WAL_HEADER_LEN);
    header.extend_from_slice(WAL_MAGIC);
    header.extend_from_slice(&WAL_VERSION.to_le_bytes());
    header.extend_from_slice(&generation.to_le_bytes());
    wal.write_all(&header)?;
    wal.flush()
}

/// A new log of `generation` at `path` (any file there is removed first), open for appending.
/// A log is never emptied in place: ext4 flushes a file truncated to zero when it is closed,
/// which can take seconds for a log of gigabytes that is about to be deleted anyway.
fn create_wal(path: &Path, generation: u64) -> Result<File, PersistError> {
    remove_if_exists(path)?;
    let mut wal = OpenOptions::new()
        .read(true)
        .append(true)
        .create_new(true)
        .open(path)
        .map_err(io_error(path))?;
    write_header(&mut wal, generation).map_err(io_error(path))?;
    Ok(wal)
}

/// Opens the log at `path` (creating it if missing), replays what it holds after a snapshot of
/// `generation` into `table` and `meta`, and leaves it ready to append to: a torn last record
/// cut off, a stale or empty log started over. Returns it with its length.
fn open_wal(
    path: &Path,
    generation: u64,
    table: &mut Table,
    meta: &mut Meta,
) -> Result<(File, u64), PersistError> {
    let mut wal = OpenOptions::new()
        .read(true)
        .append(true)
        .create(true)
        .open(path)
        .map_err(io_error(path))?;
    let mut log = Vec::new();
    wal.read_to_end(&mut log).map_err(io_error(path))?;
    let len = match replay_wal(&log, generation, table, meta).map_err(in_file(path))? {
        Replay::Complete => log.len() as u64,
        Replay::TornAt(end) => {
            let dropped = log.len() - end;
            tracing::warn!(path = %path.display(), dropped, "cut off a torn last record");
            wal.set_len(end as u64).map_err(io_error(path))?;
            end as u64
        }
        Replay::Restart => {
            drop(wal);
            return Ok((create_wal(path, generation)?, WAL_HEADER_LEN as u64));
        }
    };
    Ok((wal, len))
}

fn remove_if_exists(path: &Path) -> Result<(), PersistError> {
    match fs::remove_file(path) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => Err(PersistError::Io {
            path: path.to_path_buf(),
            error: e,
        }),
        _ => Ok(()),
    }
}

fn read_if_exists(path: &Path) -> Result<Option<Vec<u8>>, PersistError> {
    match fs::read(path) {
        Ok(bytes) => Ok(Some(bytes)),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
        Err(error) => Err(PersistError::Io {
            path: path.to_path_buf(),
            error,
        }),
    }
}

fn io_error(path: &Path) -> impl FnOnce(io::Error) -> PersistError + '_ {
    move |error| PersistError::Io {
        path: path.to_path_buf(),
        error,
    }
}

fn in_file(path: &Path) -> impl FnOnce(PersistError) -> PersistError + '_ {
    move |error| PersistError::File {
        path: path.to_path_buf(),
        error: Box::new(error),
    }
}

/// `magic (8 bytes), version u32, CRC32 of the body u32, body` ([`SnapshotJob::write`] writes
/// the same in two parts).
#[cfg(test)]
fn seal(magic: &[u8; 8], version: u32, body: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(SEAL_LEN + body.len());
    out.extend_from_slice(magic);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(body).to_le_bytes());
    out.extend_from_slice(body);
    out
}

/// The body of bytes made by [`seal`] with this magic and version, once its checksum matches.
fn open_sealed<'a>(
    bytes: &'a [u8],
    magic: &[u8; 8],
    version: u32,
    what: &'static str,
) -> Result<&'a [u8], PersistError> {
    let mut r = Reader::new(bytes);
    if r.take(magic.len(), "magic")? != magic {
        return Err(PersistError::Corrupt(format!(
            "not a LatentDrive {what} (bad magic)"
        )));
    }
    let found = r.u32("version")?;
    if found != version {
        return Err(PersistError::UnsupportedVersion {
            what,
            found,
            supported: version,
        });
    }
    let crc = r.u32("checksum")?;
    let body = r.take(r.remaining(), "body")?;
    if checksum_fails(body, crc) {
        return Err(PersistError::Corrupt(format!("{what}: checksum mismatch")));
    }
    Ok(body)
}

const SEAL_LEN: usize = 8 + 4 + 4;

/// Whether `bytes` do not match their stored CRC32. A fuzzing build (`cfg(fuzzing)`, set by
/// `cargo afl`) accepts any checksum, so that the fuzzer reaches the decoding behind it.
fn checksum_fails(bytes: &[u8], crc: u32) -> bool {
    !cfg!(fuzzing) && crc32fast::hash(bytes) != crc
}

/// Reads little-endian values from a byte slice; running out is an error.
struct Reader<'a> {
    bytes: &'a [u8],
    position: usize,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Self {
        Reader { bytes, position: 0 }
    }

    fn position(&self) -> usize {
        self.position
    }

    fn remaining(&self) -> usize {
        self.bytes.len() - self.position
    }

    /// The next `n` bytes; `what` names them in the error.
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], PersistError> {
        if n > self.remaining() {
            return Err(PersistError::Corrupt(format!(
                "truncated: {what} needs {n} bytes at byte {}, {} left",
                self.position,
                self.remaining()
            )));
        }
        let bytes = &self.bytes[self.position..self.position + n];
        self.position += n;
        Ok(bytes)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], PersistError> {
        let mut array = [0; N];
        array.copy_from_slice(self.take(N, what)?);
        Ok(array)
    }

    fn u32(&mut self, what: &str) -> Result<u32, PersistError> {
        self.array(what).map(u32::from_le_bytes)
    }

    fn u64(&mut self, what: &str) -> Result<u64, PersistError> {
        self.array(what).map(u64::from_le_bytes)
    }

    fn f64(&mut self, what: &str) -> Result<f64, PersistError> {
        self.array(what).map(f64::from_le_bytes)
    }

    /// A transition record (the wire format's).
    fn transition(&mut self) -> Result<Transition, PersistError> {
        let bytes = self.take(TRANSITION_BYTES, "transition")?;
        wire::read_transition_record(bytes, u8::MAX)
            .map_err(|e| PersistError::Corrupt(format!("transition: {e}")))
    }

    /// Checks that everything was read.
    fn finish(&self, what: &str) -> Result<(), PersistError> {
        match self.remaining() {
            0 => Ok(()),
            n => Err(PersistError::Corrupt(format!(
                "{what}: {n} unexpected bytes at the end"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::transition::LATENT_DIM;

    /// A directory removed when dropped.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> TempDir {
            let dir = std::env::temp_dir()
                .join(format!("latentdrive-replay-{}-{name}", std::process::id()));
            let _ = fs::remove_dir_all(&dir);
            TempDir(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    fn cfg(capacity: usize) -> ReplayConfig {
        ReplayConfig {
            capacity,
            min_size: 1,
            samples_per_insert: 0.0,
            rate_tolerance: 1.0,
            ..ReplayConfig::default()
        }
    }

    fn seeded(cfg: ReplayConfig, seed: u64) -> ReplayConfig {
        ReplayConfig { seed, ..cfg }
    }

    /// Batch `sequence` of `actor`: `len` transitions with distinct contents.
    fn batch(actor: u32, sequence: u64, len: usize) -> Vec<Transition> {
        (0..len)
            .map(|i| {
                let mut t = Transition::zeroed();
                t.actor = actor;
                t.episode = sequence;
                t.step = i as u32;
                t.action = (i % 5) as u8;
                t.reward = -(i as f32) * 0.25;
                t.done = i % 3 == 0;
                t.state[i % LATENT_DIM] = sequence as f32 + 0.5;
                t.next_state[(i + 1) % LATENT_DIM] = actor as f32;
                t.policy_version = sequence * 10;
                t
            })
            .collect()
    }

    /// What a running service does with a batch: log it, insert it, count it.
    fn accept(
        durable: &mut Durable,
        table: &mut Table,
        meta: &mut Meta,
        actor: u32,
        sequence: u64,
        len: usize,
    ) {
        let transitions = batch(actor, sequence, len);
        durable.record_batch(actor, sequence, &transitions).unwrap();
        table.insert_batch(&transitions);
        meta.record(actor, sequence, len);
    }

    fn contents(table: &Table) -> Vec<(u64, f64, Transition)> {
        table.items().map(|(k, p, t)| (k, p, t.clone())).collect()
    }

    #[test]
    fn reopen_without_snapshot_replays_the_log() {
        let dir = TempDir::new("wal-only");
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 1)).unwrap();
        assert!(table.is_empty());
        assert_eq!(meta, Meta::default());
        for sequence in 0..5 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 7);
            accept(&mut durable, &mut table, &mut meta, 2, sequence, 3);
        }
        drop(durable);
        let (_, recovered, recovered_meta) = Durable::open(&dir.0, seeded(cfg(100), 1)).unwrap();
        assert_eq!(contents(&recovered), contents(&table));
        assert_eq!(recovered.stats(), table.stats());
        assert_eq!(recovered_meta, meta);
        assert_eq!(meta.last_sequence, BTreeMap::from([(1, 4), (2, 4)]));
        assert_eq!((meta.accepted_batches, meta.accepted_transitions), (10, 50));
    }

    #[test]
    fn snapshot_then_more_batches_recovers_everything() {
        let dir = TempDir::new("snapshot");
        let prioritized = ReplayConfig {
            prioritized: true,
            ..cfg(100)
        };
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(prioritized.clone(), 2)).unwrap();
        for sequence in 0..4 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 5);
        }
        table.update_priorities(&[(3, 2.0), (7, 0.5)]);
        durable.snapshot(&table, &meta).unwrap();
        assert_eq!(durable.wal_bytes(), WAL_HEADER_LEN as u64);
        for sequence in 4..7 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 5);
        }
        accept(&mut durable, &mut table, &mut meta, 9, 0, 2);
        drop(durable);
        let (mut durable, recovered, recovered_meta) =
            Durable::open(&dir.0, seeded(prioritized.clone(), 2)).unwrap();
        assert_eq!(contents(&recovered), contents(&table));
        assert_eq!(recovered_meta, meta);
        // And once more, after another snapshot and nothing else.
        durable.snapshot(&recovered, &recovered_meta).unwrap();
        drop(durable);
        let (_, again, again_meta) = Durable::open(&dir.0, seeded(prioritized, 2)).unwrap();
        assert_eq!(again, recovered);
        assert_eq!(again_meta, meta);
    }

    #[test]
    fn torn_last_record_is_dropped_and_cut_off() {
        let dir = TempDir::new("torn");
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 3)).unwrap();
        for sequence in 0..3 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 4);
        }
        let (whole_contents, whole_meta, whole_len) =
            (contents(&table), meta.clone(), durable.wal_bytes());
        accept(&mut durable, &mut table, &mut meta, 1, 3, 4);
        drop(durable);
        let wal_path = dir.0.join(WAL_FILE);
        let record_len = RECORD_HEADER_LEN + RECORD_FIXED_LEN + 4 * TRANSITION_BYTES;
        // Into the last payload, and into its header.
        for cut in [3, 300, record_len - 2] {
            let len = fs::metadata(&wal_path).unwrap().len();
            OpenOptions::new()
                .write(true)
                .open(&wal_path)
                .unwrap()
                .set_len(len - cut as u64)
                .unwrap();
            let (mut durable, mut recovered, mut recovered_meta) =
                Durable::open(&dir.0, seeded(cfg(100), 3)).unwrap();
            assert_eq!(contents(&recovered), whole_contents, "cut {cut}");
            assert_eq!(recovered_meta, whole_meta, "cut {cut}");
            assert_eq!(durable.wal_bytes(), whole_len);
            assert_eq!(
                fs::metadata(&wal_path).unwrap().len(),
                whole_len,
                "the torn record is cut off the file"
            );
            // The sender never got an answer for the torn batch and sends it again.
            accept(&mut durable, &mut recovered, &mut recovered_meta, 1, 3, 4);
        }
        // Appending after a cut tail gives a log that reads back whole.
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 3)).unwrap();
        accept(&mut durable, &mut table, &mut meta, 2, 0, 6);
        drop(durable);
        let (_, recovered, recovered_meta) = Durable::open(&dir.0, seeded(cfg(100), 3)).unwrap();
        assert_eq!(contents(&recovered), contents(&table));
        assert_eq!(recovered_meta.accepted_batches, 5);
    }

    #[test]
    fn corrupt_middle_record_is_an_error_naming_the_file() {
        let dir = TempDir::new("corrupt");
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 4)).unwrap();
        for sequence in 0..5 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 4);
        }
        drop(durable);
        let wal_path = dir.0.join(WAL_FILE);
        let original = fs::read(&wal_path).unwrap();
        let record_len = RECORD_HEADER_LEN + RECORD_FIXED_LEN + 4 * TRANSITION_BYTES;
        // The middle byte, and the length and checksum fields of the second record.
        for at in [
            original.len() / 2,
            WAL_HEADER_LEN + record_len,
            WAL_HEADER_LEN + record_len + 5,
        ] {
            let mut log = original.clone();
            log[at] ^= 0x40;
            fs::write(&wal_path, &log).unwrap();
            let message = Durable::open(&dir.0, seeded(cfg(100), 4))
                .unwrap_err()
                .to_string();
            assert!(message.contains("wal.bin"), "byte {at}: {message}");
            assert_eq!(
                fs::read(&wal_path).unwrap(),
                log,
                "a corrupt log is left as it is"
            );
        }
    }

    #[test]
    fn corrupt_snapshot_is_an_error_naming_the_file() {
        let dir = TempDir::new("bad-snapshot");
        let (mut durable, mut table, mut meta) = Durable::open(&dir.0, seeded(cfg(10), 5)).unwrap();
        accept(&mut durable, &mut table, &mut meta, 1, 0, 4);
        durable.snapshot(&table, &meta).unwrap();
        drop(durable);
        let path = dir.0.join(SNAPSHOT_FILE);
        let mut bytes = fs::read(&path).unwrap();
        let middle = bytes.len() / 2;
        bytes[middle] ^= 1;
        fs::write(&path, &bytes).unwrap();
        let message = Durable::open(&dir.0, seeded(cfg(10), 5))
            .unwrap_err()
            .to_string();
        assert!(message.contains("snapshot.bin"), "{message}");
    }

    #[test]
    fn recovery_respects_the_capacity() {
        let dir = TempDir::new("capacity");
        let (mut durable, mut table, mut meta) = Durable::open(&dir.0, seeded(cfg(10), 6)).unwrap();
        for sequence in 0..3 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 4);
        }
        durable.snapshot(&table, &meta).unwrap();
        for sequence in 3..6 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 4);
        }
        drop(durable);
        let (_, recovered, _) = Durable::open(&dir.0, seeded(cfg(10), 6)).unwrap();
        assert_eq!(recovered.len(), 10);
        assert_eq!(
            recovered.items().map(|(k, _, _)| k).collect::<Vec<_>>(),
            (14..24).collect::<Vec<_>>()
        );
        assert_eq!(contents(&recovered), contents(&table));
        assert_eq!(recovered.stats().evictions, 14);
        // A smaller capacity on restart keeps the newest.
        let (_, smaller, _) = Durable::open(&dir.0, seeded(cfg(4), 6)).unwrap();
        assert_eq!(
            smaller.items().map(|(k, _, _)| k).collect::<Vec<_>>(),
            vec![20, 21, 22, 23]
        );
    }

    #[test]
    fn log_older_than_the_snapshot_is_not_replayed_twice() {
        let dir = TempDir::new("stale");
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 7)).unwrap();
        for sequence in 0..3 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 4);
        }
        let wal_path = dir.0.join(WAL_FILE);
        let log_before_snapshot = fs::read(&wal_path).unwrap();
        durable.snapshot(&table, &meta).unwrap();
        drop(durable);
        // The process died after the rename, before the log was emptied.
        fs::write(&wal_path, &log_before_snapshot).unwrap();
        let (mut durable, mut recovered, mut recovered_meta) =
            Durable::open(&dir.0, seeded(cfg(100), 7)).unwrap();
        assert_eq!(contents(&recovered), contents(&table));
        assert_eq!(recovered_meta, meta);
        // The log was started over for the snapshot's generation and takes new batches.
        accept(&mut durable, &mut recovered, &mut recovered_meta, 1, 3, 4);
        drop(durable);
        let (_, again, _) = Durable::open(&dir.0, seeded(cfg(100), 7)).unwrap();
        assert_eq!(again.len(), 16);
    }

    #[test]
    fn log_newer_than_the_snapshot_is_an_error() {
        let dir = TempDir::new("missing-snapshot");
        let (mut durable, table, meta) = Durable::open(&dir.0, seeded(cfg(10), 8)).unwrap();
        durable.snapshot(&table, &meta).unwrap();
        drop(durable);
        fs::remove_file(dir.0.join(SNAPSHOT_FILE)).unwrap();
        let message = Durable::open(&dir.0, seeded(cfg(10), 8))
            .unwrap_err()
            .to_string();
        assert!(
            message.contains("wal.bin") && message.contains("newer"),
            "{message}"
        );
    }

    #[test]
    fn batches_accepted_while_a_snapshot_is_written_survive_a_crash_at_any_point() {
        for crash_after_write in [false, true] {
            let dir = TempDir::new(&format!("background-{crash_after_write}"));
            let (mut durable, mut table, mut meta) =
                Durable::open(&dir.0, seeded(cfg(100), 4)).unwrap();
            for sequence in 0..3 {
                accept(&mut durable, &mut table, &mut meta, 1, sequence, 4);
            }
            let job = durable.begin_snapshot(&table, &meta).unwrap();
            assert!(dir.0.join(WAL_PREV_FILE).exists());
            assert!(matches!(
                durable.begin_snapshot(&table, &meta),
                Err(PersistError::SnapshotPending)
            ));
            // Serving goes on while the job is written: these go to the new log.
            for sequence in 3..5 {
                accept(&mut durable, &mut table, &mut meta, 1, sequence, 4);
            }
            if crash_after_write {
                let bytes = job.write().unwrap();
                assert_eq!(
                    fs::metadata(dir.0.join(SNAPSHOT_FILE)).unwrap().len(),
                    bytes
                );
                assert!(!dir.0.join(WAL_PREV_FILE).exists());
            }
            drop((job, durable));
            let (mut durable, mut recovered, mut recovered_meta) =
                Durable::open(&dir.0, seeded(cfg(100), 4)).unwrap();
            assert_eq!(
                contents(&recovered),
                contents(&table),
                "{crash_after_write}"
            );
            assert_eq!(recovered_meta, meta);
            // Recovery consolidated the two logs into a snapshot: nothing twice on the next start.
            assert!(!dir.0.join(WAL_PREV_FILE).exists());
            accept(&mut durable, &mut recovered, &mut recovered_meta, 2, 0, 4);
            drop(durable);
            let (_, again, _) = Durable::open(&dir.0, seeded(cfg(100), 4)).unwrap();
            assert_eq!(contents(&again), contents(&recovered));
            assert_eq!(again.len(), 24);
        }
    }

    #[test]
    fn a_snapshot_that_cannot_be_written_leaves_the_disk_as_it_was_and_is_written_again() {
        let dir = TempDir::new("failed-snapshot");
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 5)).unwrap();
        for sequence in 0..2 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 3);
        }
        durable.snapshot(&table, &meta).unwrap();
        let first = fs::read(dir.0.join(SNAPSHOT_FILE)).unwrap();
        accept(&mut durable, &mut table, &mut meta, 1, 2, 3);
        let job = durable.begin_snapshot(&table, &meta).unwrap();
        // Something in the way of the temporary file: the write fails.
        fs::create_dir(dir.0.join(SNAPSHOT_TMP_FILE)).unwrap();
        assert!(matches!(job.write(), Err(PersistError::Io { .. })));
        assert_eq!(fs::read(dir.0.join(SNAPSHOT_FILE)).unwrap(), first);
        accept(&mut durable, &mut table, &mut meta, 1, 3, 3);
        {
            // A crash now loses nothing: old snapshot, previous log, new log.
            let copy = TempDir::new("failed-snapshot-copy");
            fs::create_dir_all(&copy.0).unwrap();
            for f in [SNAPSHOT_FILE, WAL_FILE, WAL_PREV_FILE] {
                fs::copy(dir.0.join(f), copy.0.join(f)).unwrap();
            }
            let (_, recovered, _) = Durable::open(&copy.0, seeded(cfg(100), 5)).unwrap();
            assert_eq!(contents(&recovered), contents(&table));
        }
        fs::remove_dir(dir.0.join(SNAPSHOT_TMP_FILE)).unwrap();
        job.write().unwrap();
        durable.snapshot_written(&job);
        assert!(!durable.snapshot_pending());
        assert!(!dir.0.join(WAL_PREV_FILE).exists());
        drop(durable);
        let (_, recovered, recovered_meta) = Durable::open(&dir.0, seeded(cfg(100), 5)).unwrap();
        assert_eq!(contents(&recovered), contents(&table));
        assert_eq!(recovered_meta, meta);
    }

    #[test]
    fn after_a_failed_append_the_log_stays_a_prefix_until_a_snapshot_holds_the_rest() {
        let dir = TempDir::new("suspended");
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 6)).unwrap();
        let take = |durable: &mut Durable, table: &mut Table, meta: &mut Meta, seq: u64| {
            let transitions = batch(1, seq, 2);
            let logged = durable.record_batch(1, seq, &transitions);
            table.insert_batch(&transitions);
            meta.record(1, seq, 2);
            logged
        };
        for seq in 0..2 {
            take(&mut durable, &mut table, &mut meta, seq).unwrap();
        }
        let (prefix, prefix_meta) = (contents(&table), meta.clone());
        durable.break_log();
        assert!(matches!(
            take(&mut durable, &mut table, &mut meta, 2),
            Err(PersistError::Io { .. })
        ));
        assert!(matches!(
            take(&mut durable, &mut table, &mut meta, 3),
            Err(PersistError::Suspended(2))
        ));
        assert_eq!(durable.unlogged_batches(), 2);
        {
            // A crash now gives back the whole prefix before the failure, and says so by its
            // sequence numbers: nothing half-written, nothing out of order.
            let copy = TempDir::new("suspended-copy");
            fs::create_dir_all(&copy.0).unwrap();
            fs::copy(dir.0.join(WAL_FILE), copy.0.join(WAL_FILE)).unwrap();
            let (_, recovered, recovered_meta) =
                Durable::open(&copy.0, seeded(cfg(100), 6)).unwrap();
            assert_eq!(contents(&recovered), prefix);
            assert_eq!(recovered_meta, prefix_meta);
        }
        // A snapshot begun now holds both; one more batch comes while it is written.
        let job = durable.begin_snapshot(&table, &meta).unwrap();
        assert!(take(&mut durable, &mut table, &mut meta, 4).is_err());
        job.write().unwrap();
        durable.snapshot_written(&job);
        assert_eq!(durable.unlogged_batches(), 1, "the one after the copy");
        durable.snapshot(&table, &meta).unwrap();
        assert_eq!(durable.unlogged_batches(), 0);
        take(&mut durable, &mut table, &mut meta, 5).unwrap();
        drop(durable);
        let (_, recovered, recovered_meta) = Durable::open(&dir.0, seeded(cfg(100), 6)).unwrap();
        assert_eq!(contents(&recovered), contents(&table));
        assert_eq!(recovered_meta, meta);
        assert_eq!(recovered.len(), 12);
    }

    #[test]
    fn the_writer_thread_writes_what_it_is_given() {
        let dir = TempDir::new("writer");
        let (mut durable, mut table, mut meta) =
            Durable::open(&dir.0, seeded(cfg(100), 7)).unwrap();
        accept(&mut durable, &mut table, &mut meta, 1, 0, 5);
        let writer = SnapshotWriter::spawn().unwrap();
        let job = durable.begin_snapshot(&table, &meta).unwrap();
        writer.submit(job);
        let (job, result, _) = writer
            .finished(std::time::Duration::from_secs(30))
            .expect("written within 30 s");
        let bytes = result.unwrap();
        durable.snapshot_written(&job);
        assert!(!durable.snapshot_pending());
        assert_eq!(
            fs::metadata(dir.0.join(SNAPSHOT_FILE)).unwrap().len(),
            bytes
        );
    }

    #[test]
    fn transitions_are_the_wire_record() {
        let mut t = batch(3, 9, 2).pop().unwrap();
        t.bootstrap_steps = 3;
        t.reward = f32::MIN_POSITIVE;
        let mut bytes = Vec::new();
        wire::put_transition(&mut bytes, &t);
        assert_eq!(bytes.len(), TRANSITION_BYTES);
        assert_eq!(TRANSITION_BYTES, 544);
        let mut r = Reader::new(&bytes);
        assert_eq!(r.transition().unwrap(), t);
        r.finish("transition").unwrap();
        assert!(
            Reader::new(&bytes[..TRANSITION_BYTES - 1])
                .transition()
                .is_err()
        );
    }

    #[test]
    fn files_of_the_first_format_are_refused_naming_their_version() {
        let dir = TempDir::new("version-1");
        let (mut durable, mut table, mut meta) = Durable::open(&dir.0, seeded(cfg(10), 1)).unwrap();
        accept(&mut durable, &mut table, &mut meta, 1, 0, 4);
        durable.snapshot(&table, &meta).unwrap();
        accept(&mut durable, &mut table, &mut meta, 1, 1, 4);
        drop(durable);
        // The version field follows the 8-byte magic in both files.
        for (file, what) in [(SNAPSHOT_FILE, "snapshot"), (WAL_FILE, "replay log")] {
            let path = dir.0.join(file);
            let good = fs::read(&path).unwrap();
            let mut old = good.clone();
            old[8..12].copy_from_slice(&1u32.to_le_bytes());
            fs::write(&path, &old).unwrap();
            let message = Durable::open(&dir.0, seeded(cfg(10), 1))
                .unwrap_err()
                .to_string();
            assert!(
                message.contains(file)
                    && message.contains(&format!("unsupported {what} format version 1"))
                    && message.contains("reads version 2"),
                "{message}"
            );
            fs::write(&path, &good).unwrap();
        }
        let (_, recovered, _) = Durable::open(&dir.0, seeded(cfg(10), 1)).unwrap();
        assert_eq!(recovered.len(), 8);
    }

    #[test]
    fn garbage_and_truncated_snapshots_are_rejected() {
        let dir = TempDir::new("garbage");
        let (mut durable, mut table, mut meta) = Durable::open(&dir.0, seeded(cfg(4), 10)).unwrap();
        for sequence in 0..3 {
            accept(&mut durable, &mut table, &mut meta, 1, sequence, 2);
        }
        let bytes = encode_snapshot(3, &meta, &table);
        let (generation, back_meta, back) = decode_snapshot(&bytes).unwrap();
        assert_eq!((generation, &back_meta, &back), (3, &meta, &table));
        assert!(decode_snapshot(&[]).is_err());
        assert!(decode_snapshot(b"definitely not a replay snapshot").is_err());
        let mut rng = latentdrive_common::Rng::new(1);
        let noise: Vec<u8> = (0..bytes.len()).map(|_| rng.next_u64() as u8).collect();
        assert!(decode_snapshot(&noise).is_err());
        for len in (0..bytes.len()).step_by(7).chain([bytes.len() - 1]) {
            assert!(
                decode_snapshot(&bytes[..len]).is_err(),
                "truncated to {len} bytes"
            );
        }
        for i in (0..bytes.len()).step_by(13) {
            let mut flipped = bytes.clone();
            flipped[i] ^= 0x10;
            assert!(decode_snapshot(&flipped).is_err(), "byte {i} flipped");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(decode_snapshot(&longer).is_err(), "trailing bytes");
        // A checksummed body that lies about its item count.
        let body = open_sealed(&bytes, SNAPSHOT_MAGIC, SNAPSHOT_VERSION, "snapshot").unwrap();
        let count_at = body.len() - table.len() * ITEM_BYTES - 8;
        let mut lying = body.to_vec();
        lying[count_at..count_at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode_snapshot(&seal(SNAPSHOT_MAGIC, SNAPSHOT_VERSION, &lying)).is_err());
    }
}
