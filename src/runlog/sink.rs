//! Where a running pipeline puts its run-log records as they happen: a sink trait with
//! the in-memory, the streaming-file and the channel implementations, a tee to two
//! sinks, and the record builders both runners share (events, landmark maps, logged
//! frames). Records reach a
//! sink in the order the stages applied them (the order `roomba replay` re-applies).

use crate::estimation::Estimator;
use crate::runlog::{frame_record, Level, Record, RunLogError, RunLogWriter};
use crate::time::Time;
use crossbeam_channel::Sender;
use opencv::prelude::MatTraitConst;

/// Takes records as the run goes. Never fails the run: a sink that cannot store a
/// record keeps the first error for the end of the run and counts what it lost.
pub trait Sink {
    /// Store one record.
    fn put(&mut self, rec: Record);
}

impl Sink for Vec<Record> {
    fn put(&mut self, rec: Record) {
        self.push(rec);
    }
}

/// No sink: records are dropped (an optional sink, e.g. the live view when off).
impl<S: Sink> Sink for Option<S> {
    fn put(&mut self, rec: Record) {
        if let Some(s) = self {
            s.put(rec);
        }
    }
}

/// Gives every record to two sinks, the first a copy (e.g. the run log and the live
/// view). Take them back with [`Tee::into_parts`] to close them.
pub struct Tee<A, B> {
    /// Gets a clone of each record.
    pub first: A,
    /// Gets each record itself.
    pub second: B,
}

impl<A: Sink, B: Sink> Tee<A, B> {
    /// A tee to `first` and `second`.
    pub fn new(first: A, second: B) -> Self {
        Self { first, second }
    }

    /// The two sinks.
    pub fn into_parts(self) -> (A, B) {
        (self.first, self.second)
    }
}

impl<A: Sink, B: Sink> Sink for Tee<A, B> {
    fn put(&mut self, rec: Record) {
        self.first.put(rec.clone());
        self.second.put(rec);
    }
}

/// Streams records into an MCAP run log; chunks are closed as the writer's options
/// say, so a killed run stays readable up to its last chunk.
pub struct LogSink {
    /// The writer; `None` after it failed (later records are counted as lost).
    writer: Option<RunLogWriter>,
    /// The first write error.
    error: Option<RunLogError>,
    /// Records not stored because the writer had failed.
    lost: u64,
}

impl LogSink {
    /// Stream into `writer`.
    pub fn new(writer: RunLogWriter) -> Self {
        Self {
            writer: Some(writer),
            error: None,
            lost: 0,
        }
    }

    /// Close the log (summary and footer). Returns the first error of the run, if any,
    /// with the number of records lost after it.
    pub fn finish(mut self) -> Result<(), (RunLogError, u64)> {
        if let Some(w) = self.writer.take() {
            if let Err(e) = w.finish() {
                self.error.get_or_insert(e);
            }
        }
        match self.error {
            Some(e) => Err((e, self.lost)),
            None => Ok(()),
        }
    }
}

impl Sink for LogSink {
    fn put(&mut self, rec: Record) {
        let Some(w) = self.writer.as_mut() else {
            self.lost += 1;
            return;
        };
        if let Err(e) = w.write(&rec) {
            tracing::error!("run log: {e}; later records are not stored");
            self.error = Some(e);
            self.writer = None;
            self.lost += 1;
        }
    }
}

/// Sends records to the recorder thread. The channel is unbounded on purpose: the
/// recorder only serializes and appends (far faster than the stages produce), and a
/// full queue must never make a stage drop data or block the control loop.
#[derive(Clone)]
pub struct ChannelSink {
    /// To the recorder.
    tx: Sender<Record>,
}

impl ChannelSink {
    /// A sink feeding `tx`.
    pub fn new(tx: Sender<Record>) -> Self {
        Self { tx }
    }
}

impl Sink for ChannelSink {
    fn put(&mut self, rec: Record) {
        // The recorder hung up only after shutdown; nothing is left to keep it for.
        let _ = self.tx.send(rec);
    }
}

/// Log frame `seq` (every `[pipeline] log_frame_every`th, downsampled) into `sink`;
/// only a logged frame is copied.
pub fn log_frame(
    sink: &mut dyn Sink,
    p: &crate::config::PipelineParams,
    seq: u64,
    stamp: Time,
    image: &impl MatTraitConst,
) {
    let every = u64::from(p.log_frame_every);
    if every == 0 || seq % every != 0 {
        return;
    }
    match image
        .try_clone()
        .map_err(|e| e.to_string())
        .and_then(|m| frame_record(stamp, &m, p.log_frame_width as i32).map_err(|e| e.to_string()))
    {
        Ok(r) => sink.put(r),
        Err(e) => tracing::warn!("frame {seq} not logged: {e}"),
    }
}

/// An info event record.
pub fn event(t: Time, text: &str) -> Record {
    Record::Event {
        t,
        level: Level::Info,
        text: text.to_string(),
    }
}

/// The landmark map as a record.
pub fn landmarks_record(t: Time, est: &Estimator) -> Record {
    Record::Landmarks {
        t,
        tags: est
            .landmarks()
            .iter()
            .map(|l| (l.id, l.pose, l.cov))
            .collect(),
    }
}
