//! The recorder stage: the only writer of the run log.

use crate::runlog::sink::Sink;
use crate::runlog::Record;
use crossbeam_channel::Receiver;

/// Put every record into `recorder` in arrival order until every sender has hung up
/// (each stage's sink and the runner's own, dropped last).
pub(crate) fn recorder_loop<S: Sink>(records: Receiver<Record>, recorder: &mut S) {
    for rec in records.iter() {
        recorder.put(rec);
    }
}
