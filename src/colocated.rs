//! `learner.colocated_replay`: a replay table inside the learner's process, fed by the same
//! transition subscription the replay service uses, as a [`SampleSource`]. It lives here, where
//! the learner and replay crates are wired together, so neither links the other.

use latentdrive_common::config::Config;
use latentdrive_common::keys::Keys;
use latentdrive_common::layout::RunDir;
use latentdrive_common::transition::SampledTransition;
use latentdrive_common::wire::WireStats;
use latentdrive_learner::service::SourceFactory;
use latentdrive_learner::source::{SampleSource, SourceError};
use latentdrive_replay::ingest::Ingest;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How long [`ColocatedReplay::next_batch`] waits for the table to allow a sample.
const WAIT: Duration = Duration::from_millis(50);

/// A durable table in `<run>/learner/replay`, fed by transition messages from a channel.
pub struct ColocatedReplay {
    ingest: Ingest,
    rx: mpsc::Receiver<Vec<u8>>,
    batch_size: usize,
    /// How often the table is snapshotted (so that its log does not grow without end).
    snapshot_every: Duration,
    _sub: Option<zenoh::pubsub::Subscriber<()>>,
}

fn source_error(e: impl std::fmt::Display) -> SourceError {
    SourceError(e.to_string())
}

impl ColocatedReplay {
    /// A table around `ingest`, fed by what arrives on `rx`.
    pub fn new(ingest: Ingest, rx: mpsc::Receiver<Vec<u8>>, batch_size: usize) -> Self {
        ColocatedReplay {
            ingest,
            rx,
            batch_size,
            snapshot_every: Duration::MAX,
            _sub: None,
        }
    }

    /// The run's co-located table, subscribed to every actor's transitions.
    pub fn subscribe(
        session: &zenoh::Session,
        keys: &Keys,
        cfg: &Config,
    ) -> Result<Self, SourceError> {
        let dir = RunDir::new(&cfg.run.dir).colocated_replay();
        let ingest = Ingest::open(&cfg.replay, cfg.sim.actions.len() as u8, Some(&dir))
            .map_err(source_error)?;
        let (tx, rx) = mpsc::channel();
        let sub = session
            .declare_subscriber(keys.transitions_all())
            .callback(move |s| {
                let _ = tx.send(s.payload().to_bytes().into_owned());
            })
            .wait()
            .map_err(source_error)?;
        let mut source = ColocatedReplay::new(ingest, rx, cfg.learner.batch_size);
        source.snapshot_every =
            Duration::try_from_secs_f64(cfg.replay.snapshot_every_s).unwrap_or(Duration::MAX);
        source._sub = Some(sub);
        Ok(source)
    }

    /// The learner's source factory for this configuration.
    pub fn factory(cfg: &Config) -> SourceFactory<'_> {
        Box::new(move |session, keys| {
            Ok(Box::new(ColocatedReplay::subscribe(session, keys, cfg)?) as Box<dyn SampleSource>)
        })
    }

    fn take(&mut self, bytes: &[u8]) -> Result<(), SourceError> {
        self.ingest.on_transitions(bytes).map_err(source_error)?;
        Ok(())
    }
}

impl SampleSource for ColocatedReplay {
    fn next_batch(&mut self) -> Result<Option<Vec<SampledTransition>>, SourceError> {
        let deadline = Instant::now() + WAIT;
        // In the background: this waits only while the table is copied.
        self.ingest.snapshot_tick(self.snapshot_every);
        loop {
            while let Ok(bytes) = self.rx.try_recv() {
                self.take(&bytes)?;
            }
            self.ingest.drain_pending().map_err(source_error)?;
            if let Ok(batch) = self.ingest.sample(self.batch_size) {
                return Ok(Some(batch));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            if let Ok(bytes) = self.rx.recv_timeout(Duration::from_millis(5)) {
                self.take(&bytes)?;
            }
        }
    }

    fn update_priorities(&mut self, updates: Vec<(u64, f32)>) {
        let updates: Vec<(u64, f64)> = updates.into_iter().map(|(k, p)| (k, p as f64)).collect();
        self.ingest.table.update_priorities(&updates);
    }

    fn wire_stats(&self) -> WireStats {
        self.ingest.wire.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::transitions as batch;
    use latentdrive_common::config::ReplayConfig;
    use latentdrive_common::sequence;
    use latentdrive_common::wire::encode_transitions;

    #[test]
    fn it_samples_what_the_subscription_delivered_once_the_table_allows() {
        let cfg = ReplayConfig {
            capacity: 100,
            min_size: 20,
            samples_per_insert: 0.0,
            ..ReplayConfig::default()
        };
        let ingest = Ingest::open(&cfg, 3, None).unwrap();
        let (tx, rx) = mpsc::channel();
        let mut source = ColocatedReplay::new(ingest, rx, 8);
        tx.send(encode_transitions(
            4,
            sequence::compose(1, 0),
            &batch(4, 10),
        ))
        .unwrap();
        // 10 of the 20 it waits for: no batch within the wait.
        assert_eq!(source.next_batch().unwrap(), None);
        tx.send(encode_transitions(
            4,
            sequence::compose(1, 1),
            &batch(4, 10),
        ))
        .unwrap();
        tx.send(b"garbage".to_vec()).unwrap();
        let got = source.next_batch().unwrap().expect("a batch");
        assert_eq!(got.len(), 8);
        assert!(got.iter().all(|s| s.transition.actor == 4 && s.key < 20));
        let stats = source.wire_stats();
        assert_eq!((stats.accepted, stats.rejected), (2, 1));
        source.update_priorities(vec![(got[0].key, 5.0)]);
        assert_eq!(source.ingest.table.priority(got[0].key), Some(5.0 + 1e-6));
    }
}
