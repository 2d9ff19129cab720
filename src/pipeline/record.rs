//! Where a running pipeline puts its run-log records as they happen: a sink trait with
//! the in-memory, the streaming-file and the channel implementations. Records reach a
//! sink in the order the stages applied them (the order `roomba replay` re-applies).

use crate::report::runlog::{Record, RunLogError, RunLogWriter};
use crossbeam_channel::Sender;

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

/// A sink that drops everything (runs whose caller only wants the in-memory trace).
#[derive(Debug, Default)]
pub struct Discard;

impl Sink for Discard {
    fn put(&mut self, _rec: Record) {}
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
