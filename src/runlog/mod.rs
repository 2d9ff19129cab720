//! Run logs: the `Record`s a run produces (everything `roomba report` and `roomba
//! replay` need), written to and read back from an MCAP file, `runs/<timestamp>/run.mcap`.
//!
//! Each record kind has its own channel `/roomba/<kind>` carrying the whole record as
//! lossless JSON (`wire`): reading back gives bit-identical numbers. Kinds that a
//! Foxglove well-known schema fits are also written to Foxglove channels (`foxglove`)
//! so the run opens in Foxglove. Chunks are closed every N records and every second of
//! run time, so a killed run (no footer, file cut mid-chunk) is readable up to its last
//! complete chunk; the reader says when a log was cut short.

pub mod foxglove;
pub mod sink;
pub mod wire;

use crate::geometry::Pose2;
use crate::msg::{PoseEstimate, TagMeasurement, Twist, WheelPwm};
use crate::time::Time;
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Prefix of the exact channels; everything else in a log is for viewers.
pub const ROOMBA_TOPIC_PREFIX: &str = "/roomba/";
/// MCAP profile and library names written in the header.
const LIBRARY: &str = concat!("roomba ", env!("CARGO_PKG_VERSION"));
/// The run log's file name inside its run directory.
pub const RUN_LOG_FILE: &str = "run.mcap";

/// Severity of an `Event`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// Detail for debugging.
    Debug,
    /// Normal progress (start, plan complete).
    Info,
    /// Something degraded (drops, stale commands, a collision).
    Warn,
    /// A fault that stopped or will stop the run.
    Error,
}

impl Level {
    /// The `foxglove.Log` level number.
    pub fn foxglove(self) -> u8 {
        match self {
            Level::Debug => 1,
            Level::Info => 2,
            Level::Warn => 3,
            Level::Error => 4,
        }
    }
}

/// One entry of a run log. All quantities SI (m, rad, s); times are pipeline-clock
/// seconds (simulated time in `sim`), the clock every `Stamped` carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Record {
    /// Written first: everything needed to rebuild the world and the run's setup.
    Meta {
        /// The config file's text (world, robot, every stage's parameters).
        config_toml: String,
        /// The plan CSV's text.
        plan_csv: String,
        /// The camera calibration's text (empty when there is none).
        camera_toml: String,
        /// `run`, `sim` (threaded) or `lockstep` (the report shows it).
        mode: String,
        /// The simulator's seed (`None` on the robot).
        seed: Option<u64>,
        /// Wall-clock start, ISO 8601 UTC (for people; not used in arithmetic).
        started: String,
        /// The motor calibration's text (empty when none): `roomba replay` rebuilds
        /// the follower's tuned gains and the motor model from it.
        #[serde(default)]
        motors_toml: String,
        /// Where and when the estimator started: `[t0, x, y, yaw]` (pipeline-clock s,
        /// m, rad). `None` in logs written before replay existed.
        #[serde(default)]
        start: Option<[f64; 4]>,
        /// `--randomize R`: the simulator's drawn robot, camera and room, as the
        /// `[sim]` TOML block `roomba sim` printed. `None` when not randomized.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        randomized: Option<String>,
        /// `--resume RUN`: the run this one continues, and everything it needs of it.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        resumed: Option<Box<Resumed>>,
    },
    /// The tags detected in one frame.
    Detections {
        /// Capture time of the frame, s.
        #[serde(with = "wire::num")]
        t_capture: Time,
        /// When the detections reached the estimator, s (latency = arrival - capture).
        #[serde(with = "wire::num")]
        t_arrival: Time,
        /// Frame sequence number.
        frame_seq: u64,
        /// The accepted tag measurements in `base_link`.
        #[serde(with = "wire::tags")]
        tags: Vec<TagMeasurement>,
    },
    /// The robot pose estimate (what the follower steered by).
    Estimate {
        /// Time the estimate is valid at, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// Pose in `map` and its covariance.
        #[serde(with = "wire::estimate")]
        estimate: PoseEstimate,
    },
    /// Landmark (tag) estimates: id, pose in `map`, marginal covariance of (x, y, yaw).
    Landmarks {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// `(id, pose, covariance)` of every mapped tag.
        #[serde(with = "wire::landmarks")]
        tags: Vec<(u32, Pose2, Matrix3<f64>)>,
    },
    /// A velocity command from the follower.
    Command {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// Body twist commanded.
        #[serde(with = "wire::twist")]
        twist: Twist,
    },
    /// Wheel PWM sent to the motor board.
    Pwm {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// FL, FR, BL, BR.
        #[serde(with = "wire::pwm")]
        pwm: WheelPwm,
    },
    /// Simulation ground truth of the robot pose.
    Truth {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// True pose in `map`.
        #[serde(with = "wire::pose")]
        pose: Pose2,
    },
    /// Simulation ground truth of the tags (when absent the report uses the config's).
    TrueTags {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// `(id, true pose)` of every tag.
        #[serde(with = "wire::true_tags")]
        tags: Vec<(u32, Pose2)>,
    },
    /// The robot footprint touched a wall or obstacle (one record per contact event).
    Collision {
        /// Time of first contact, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// True pose at contact.
        #[serde(with = "wire::pose")]
        pose: Pose2,
        /// What was hit, e.g. `wall` or `obstacle 2`.
        with: String,
    },
    /// Something a person should read (start, faults, plan complete).
    Event {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// Severity.
        level: Level,
        /// The message.
        text: String,
    },
    /// Plan progress.
    Progress {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// Waypoints reached so far (`index == total`: the plan is complete).
        index: usize,
        /// Waypoints in the plan.
        total: usize,
        /// Path length left along the plan, m.
        #[serde(with = "wire::num")]
        remaining_m: f64,
    },
    /// Free-form figures the pipeline computes (latency p50/p99, drops, gated counts,
    /// loop jitter) as a JSON object; the last one is the run's final statistics.
    Stats {
        /// Time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// A JSON object, e.g. `{"latency_p99_ms": 912.0, "drops": {"frames": 3}}`.
        json: String,
    },
    /// A downsampled camera frame.
    Frame {
        /// Capture time, s.
        #[serde(with = "wire::num")]
        t: Time,
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
        /// The image, PNG-encoded.
        #[serde(with = "wire::bytes")]
        png: Vec<u8>,
    },
}

impl Record {
    /// The kind's name: the `kind` field on the wire and the channel `/roomba/<kind>`.
    pub fn kind(&self) -> &'static str {
        match self {
            Record::Meta { .. } => "meta",
            Record::Detections { .. } => "detections",
            Record::Estimate { .. } => "estimate",
            Record::Landmarks { .. } => "landmarks",
            Record::Command { .. } => "command",
            Record::Pwm { .. } => "pwm",
            Record::Truth { .. } => "truth",
            Record::TrueTags { .. } => "true_tags",
            Record::Collision { .. } => "collision",
            Record::Event { .. } => "event",
            Record::Progress { .. } => "progress",
            Record::Stats { .. } => "stats",
            Record::Frame { .. } => "frame",
        }
    }

    /// The record's time, s (`None` for `Meta`); for detections, the arrival time,
    /// when the run knew of them.
    pub fn time(&self) -> Option<Time> {
        match self {
            Record::Meta { .. } => None,
            Record::Detections { t_arrival, .. } => Some(*t_arrival),
            Record::Estimate { t, .. }
            | Record::Landmarks { t, .. }
            | Record::Command { t, .. }
            | Record::Pwm { t, .. }
            | Record::Truth { t, .. }
            | Record::TrueTags { t, .. }
            | Record::Collision { t, .. }
            | Record::Event { t, .. }
            | Record::Progress { t, .. }
            | Record::Stats { t, .. }
            | Record::Frame { t, .. } => Some(*t),
        }
    }
}

impl Record {
    /// The `Meta` record of a run from the files it uses: the config, the plan and the
    /// camera calibration (`None` or a missing file: empty text), read as they are now.
    pub fn meta_from_files(
        config: &Path,
        plan: &Path,
        camera: Option<&Path>,
        mode: &str,
        seed: Option<u64>,
        started: SystemTime,
    ) -> Result<Record, RunLogError> {
        let read = |p: &Path| {
            std::fs::read_to_string(p).map_err(|source| RunLogError::Io {
                path: p.to_path_buf(),
                source,
            })
        };
        let camera_toml = match camera {
            Some(c) if c.exists() => read(c)?,
            _ => String::new(),
        };
        Ok(Record::Meta {
            config_toml: read(config)?,
            plan_csv: read(plan)?,
            camera_toml,
            mode: mode.to_string(),
            seed,
            started: iso8601_utc(started),
            motors_toml: String::new(),
            start: None,
            randomized: None,
            resumed: None,
        })
    }

    /// This `Meta` record with the motor calibration's text and the estimator's start
    /// (what `roomba replay` needs); other records are returned unchanged.
    pub fn with_run_start(mut self, motors: String, t0: Time, pose: Pose2) -> Record {
        if let Record::Meta {
            motors_toml, start, ..
        } = &mut self
        {
            *motors_toml = motors;
            *start = Some([t0, pose.x, pose.y, pose.yaw]);
        }
        self
    }

    /// This `Meta` record of a run resuming another (other records unchanged).
    pub fn with_resumed(mut self, from: Option<Resumed>) -> Record {
        if let Record::Meta { resumed, .. } = &mut self {
            *resumed = from.map(Box::new);
        }
        self
    }

    /// This `Meta` record with the `--randomize` draw (other records unchanged).
    pub fn with_randomized(mut self, drawn: Option<String>) -> Record {
        if let Record::Meta { randomized, .. } = &mut self {
            *randomized = drawn;
        }
        self
    }
}

/// What a resumed run (`--resume RUN`) continues from, stored in its `Meta`: its
/// start is rebuilt from this alone (`roomba replay` needs nothing else), and its
/// figures count the floor the runs before it swept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resumed {
    /// The log resumed, as an absolute path when it could be made one.
    pub log: String,
    /// That log's `Meta::started` (tells the file resumed from one put in its place).
    pub started: String,
    /// Runs before this one (1 for the first resume of a run).
    pub runs: u32,
    /// The plan's first waypoint not yet reached (index into the plan).
    pub next_waypoint: usize,
    /// The pose estimate the run before ended with, and its covariance.
    #[serde(with = "wire::estimate")]
    pub estimate: PoseEstimate,
    /// The simulated robot's true pose at that end (simulation only): where the
    /// simulator puts it back, since nobody moved it.
    pub true_pose: Option<[f64; 3]>,
    /// The landmark map the run before ended with: id, pose, marginal covariance.
    #[serde(with = "wire::landmarks")]
    pub landmarks: Vec<(u32, Pose2, Matrix3<f64>)>,
    /// Time the runs before took together, s.
    pub prior_duration_s: f64,
    /// Path the runs before drove together (truth in simulation), m.
    pub prior_path_length_m: f64,
    /// Contacts in the runs before.
    pub prior_collisions: usize,
    /// The floor the estimated footprint swept in the runs before.
    pub swept_estimate: Cells,
    /// The floor the true footprint swept in the runs before (simulation only).
    pub swept_truth: Option<Cells>,
}

/// Visit counts of a coverage grid (`nx` x `ny` cells of `cell` m, row by row from
/// the room's origin), run-length coded as `[count, cells]` pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cells {
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// Cell edge, m.
    pub cell: f64,
    /// `[visits, run length]`, covering the grid in row order.
    pub runs: Vec<[u32; 2]>,
}

/// A `Frame` record of a camera image taken at `t`: downsampled (area averaging) so
/// it is at most `max_width` px wide, PNG-encoded.
pub fn frame_record(
    t: Time,
    img: &opencv::core::Mat,
    max_width: i32,
) -> Result<Record, RunLogError> {
    use opencv::prelude::*;
    let bad = |e: opencv::Error| RunLogError::Image {
        reason: e.to_string(),
    };
    let (w, h) = (img.cols(), img.rows());
    if w <= 0 || h <= 0 || max_width <= 0 {
        return Err(RunLogError::Image {
            reason: format!("cannot log a {w}x{h} frame at most {max_width} px wide"),
        });
    }
    let mut small = opencv::core::Mat::default();
    let src = if w > max_width {
        let nh = ((h as f64 * max_width as f64 / w as f64).round() as i32).max(1);
        opencv::imgproc::resize(
            img,
            &mut small,
            opencv::core::Size::new(max_width, nh),
            0.0,
            0.0,
            opencv::imgproc::INTER_AREA,
        )
        .map_err(bad)?;
        &small
    } else {
        img
    };
    let mut buf = opencv::core::Vector::<u8>::new();
    let ok = opencv::imgcodecs::imencode(".png", src, &mut buf, &opencv::core::Vector::new())
        .map_err(bad)?;
    if !ok {
        return Err(RunLogError::Image {
            reason: "OpenCV could not encode the frame as PNG".into(),
        });
    }
    Ok(Record::Frame {
        t,
        width: src.cols() as u32,
        height: src.rows() as u32,
        png: buf.to_vec(),
    })
}

/// Nanoseconds of `t` seconds for MCAP's log time (negative or non-finite: 0).
pub fn nanos(t: Time) -> u64 {
    if t.is_finite() && t > 0.0 {
        // Saturates at u64::MAX (584 years), far beyond any run.
        (t * 1e9).round() as u64
    } else {
        0
    }
}

/// Errors writing or reading a run log.
#[derive(Debug, thiserror::Error)]
pub enum RunLogError {
    /// The writer options are out of range.
    #[error("run log option {key}: {message}")]
    Options {
        /// Which option.
        key: &'static str,
        /// What was expected, with the value.
        message: String,
    },
    /// A file or directory could not be created, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The MCAP library refused an operation.
    #[error("{path}: MCAP: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// Why.
        source: mcap::McapError,
    },
    /// A record could not be encoded.
    #[error("{path}: cannot encode a `{kind}` record: {reason}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// Record kind.
        kind: &'static str,
        /// Why.
        reason: String,
    },
    /// The writer was already finished (or failed): nothing more can be written.
    #[error("{path}: the run log is already closed")]
    Closed {
        /// The file.
        path: PathBuf,
    },
    /// A message on a `/roomba/*` channel is not a valid record.
    #[error("{path}: message {index} on {topic} is not a valid record: {reason}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// Channel topic.
        topic: String,
        /// 0-based index of the message in the file.
        index: usize,
        /// Why.
        reason: String,
    },
    /// A camera frame could not be downsampled or encoded.
    #[error("cannot log a camera frame: {reason}")]
    Image {
        /// Why.
        reason: String,
    },
    /// The file is not an MCAP file at all.
    #[error("{path}: not an MCAP run log ({reason})")]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// When the writer closes a chunk (the unit a killed run can lose), and what it writes.
#[derive(Debug, Clone, PartialEq)]
pub struct RunLogOptions {
    /// Close the chunk after this many records (>= 1).
    pub flush_every_records: usize,
    /// Close the chunk once this much run time has passed since the last close, s (> 0).
    pub flush_every_s: f64,
    /// LZ4-compress chunks.
    pub compress: bool,
    /// Also write the Foxglove channels.
    pub foxglove: bool,
}

impl Default for RunLogOptions {
    fn default() -> Self {
        Self {
            flush_every_records: 1000,
            flush_every_s: 1.0,
            compress: true,
            foxglove: true,
        }
    }
}

impl RunLogOptions {
    /// Check the ranges.
    pub fn validate(&self) -> Result<(), RunLogError> {
        if self.flush_every_records == 0 {
            return Err(RunLogError::Options {
                key: "flush_every_records",
                message: "must be at least 1, got 0".into(),
            });
        }
        if !(self.flush_every_s.is_finite() && self.flush_every_s > 0.0) {
            return Err(RunLogError::Options {
                key: "flush_every_s",
                message: format!("must be a positive number (s), got {}", self.flush_every_s),
            });
        }
        Ok(())
    }
}

/// The mcap writer over a buffered file.
type McapWriter = mcap::Writer<BufWriter<File>>;

/// Writes records to an MCAP run log. Never panics; after an error the log is closed
/// and every later call returns [`RunLogError::Closed`] (what was flushed stays readable).
pub struct RunLogWriter {
    /// `None` once finished or failed.
    inner: Option<McapWriter>,
    /// The file, for messages.
    path: PathBuf,
    /// Options.
    options: RunLogOptions,
    /// Channel id of each topic already announced.
    channels: HashMap<&'static str, u16>,
    /// Schema id of each schema already written.
    schemas: HashMap<&'static str, u16>,
    /// Per-channel sequence numbers.
    sequence: HashMap<u16, u32>,
    /// Records written since the last chunk close.
    since_flush: usize,
    /// Run time of the last chunk close (`None`: not yet timed).
    flushed_at: Option<Time>,
    /// Records written.
    written: u64,
}

impl RunLogWriter {
    /// Create (truncate) the log at `path`.
    pub fn create(path: &Path, options: RunLogOptions) -> Result<RunLogWriter, RunLogError> {
        options.validate()?;
        let file = File::create(path).map_err(|source| RunLogError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let compression = if options.compress {
            Some(mcap::Compression::Lz4)
        } else {
            None
        };
        let inner = mcap::WriteOptions::new()
            .compression(compression)
            .profile("")
            .library(LIBRARY)
            .create(BufWriter::new(file))
            .map_err(|source| RunLogError::Mcap {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(RunLogWriter {
            inner: Some(inner),
            path: path.to_path_buf(),
            options,
            channels: HashMap::new(),
            schemas: HashMap::new(),
            sequence: HashMap::new(),
            since_flush: 0,
            flushed_at: None,
            written: 0,
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records written so far.
    pub fn records_written(&self) -> u64 {
        self.written
    }

    /// Write one record (and its Foxglove views); closes the chunk when the options say.
    /// A `Meta` record closes its chunk at once, so even a run killed at once has it.
    pub fn write(&mut self, rec: &Record) -> Result<(), RunLogError> {
        let text = serde_json::to_vec(rec).map_err(|e| RunLogError::Encode {
            path: self.path.clone(),
            kind: rec.kind(),
            reason: e.to_string(),
        })?;
        let t = rec.time();
        let (log_time, publish_time) = match rec {
            Record::Detections {
                t_capture,
                t_arrival,
                ..
            } => (nanos(*t_arrival), nanos(*t_capture)),
            _ => {
                let n = t.map(nanos).unwrap_or(0);
                (n, n)
            }
        };
        let topic = roomba_topic(rec.kind());
        self.emit(topic, "roomba", rec.kind(), log_time, publish_time, &text)?;
        if self.options.foxglove {
            for (fx, value) in foxglove::messages(rec) {
                let bytes = serde_json::to_vec(&value).map_err(|e| RunLogError::Encode {
                    path: self.path.clone(),
                    kind: rec.kind(),
                    reason: e.to_string(),
                })?;
                self.emit(
                    fx.name,
                    "foxglove",
                    fx.schema,
                    log_time,
                    publish_time,
                    &bytes,
                )?;
            }
        }
        self.written += 1;
        self.since_flush += 1;
        let due_time = match (t, self.flushed_at) {
            (Some(now), Some(then)) => now - then >= self.options.flush_every_s,
            (Some(now), None) => {
                self.flushed_at = Some(now);
                false
            }
            _ => false,
        };
        if matches!(rec, Record::Meta { .. })
            || due_time
            || self.since_flush >= self.options.flush_every_records
        {
            self.flush()?;
            if let Some(now) = t {
                self.flushed_at = Some(now);
            }
        }
        Ok(())
    }

    /// Close the current chunk and push it to the file: everything written so far
    /// survives the process being killed.
    pub fn flush(&mut self) -> Result<(), RunLogError> {
        self.since_flush = 0;
        let r = match self.inner.as_mut() {
            Some(w) => w.flush(),
            None => return Err(self.closed()),
        };
        r.map_err(|e| self.fail(e))
    }

    /// Write the summary and footer and close the file.
    pub fn finish(mut self) -> Result<(), RunLogError> {
        self.finish_in_place()
    }

    fn finish_in_place(&mut self) -> Result<(), RunLogError> {
        let Some(mut w) = self.inner.take() else {
            return Err(self.closed());
        };
        let path = self.path.clone();
        w.finish().map_err(|source| RunLogError::Mcap {
            path: path.clone(),
            source,
        })?;
        let mut buf = w.into_inner();
        std::io::Write::flush(&mut buf).map_err(|source| RunLogError::Io { path, source })
    }

    fn closed(&self) -> RunLogError {
        RunLogError::Closed {
            path: self.path.clone(),
        }
    }

    /// Record a failure: the writer is closed from here on.
    fn fail(&mut self, source: mcap::McapError) -> RunLogError {
        // Dropping the mcap writer tries to finish the file; after an I/O error that
        // attempt fails quietly, which is all that can be done.
        self.inner = None;
        RunLogError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// Write one message on `topic`, announcing its schema and channel the first time.
    fn emit(
        &mut self,
        topic: &'static str,
        family: &str,
        schema: &'static str,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), RunLogError> {
        let channel = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let c = self.announce(topic, family, schema)?;
                self.channels.insert(topic, c);
                c
            }
        };
        let seq = self.sequence.entry(channel).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: *seq,
            log_time,
            publish_time,
        };
        let r = match self.inner.as_mut() {
            Some(w) => w.write_to_known_channel(&header, data),
            None => return Err(self.closed()),
        };
        r.map_err(|e| self.fail(e))
    }

    fn announce(
        &mut self,
        topic: &'static str,
        family: &str,
        schema: &'static str,
    ) -> Result<u16, RunLogError> {
        let schema_name: &'static str = if family == "roomba" {
            roomba_schema_name(schema)
        } else {
            schema
        };
        let text = if family == "roomba" {
            roomba_schema_text(schema)
        } else {
            foxglove::schema_text(schema)
        };
        let Some(w) = self.inner.as_mut() else {
            return Err(self.closed());
        };
        let r = match self.schemas.get(schema_name) {
            Some(&id) => Ok(id),
            None => w.add_schema(schema_name, "jsonschema", text.as_bytes()),
        };
        let r = r.and_then(|sid| {
            self.schemas.insert(schema_name, sid);
            w.add_channel(sid, topic, "json", &BTreeMap::new())
        });
        r.map_err(|e| self.fail(e))
    }
}

impl Drop for RunLogWriter {
    fn drop(&mut self) {
        if self.inner.is_some() {
            // A writer dropped without `finish` (a panic elsewhere, an early return)
            // still leaves a complete file when it can.
            let _ = self.finish_in_place();
        }
    }
}

/// Every record kind, in the order they are documented.
pub const KINDS: [&str; 13] = [
    "meta",
    "detections",
    "estimate",
    "landmarks",
    "command",
    "pwm",
    "truth",
    "true_tags",
    "collision",
    "event",
    "progress",
    "stats",
    "frame",
];

/// `/roomba/<kind>` for a kind from [`KINDS`].
fn roomba_topic(kind: &'static str) -> &'static str {
    match kind {
        "meta" => "/roomba/meta",
        "detections" => "/roomba/detections",
        "estimate" => "/roomba/estimate",
        "landmarks" => "/roomba/landmarks",
        "command" => "/roomba/command",
        "pwm" => "/roomba/pwm",
        "truth" => "/roomba/truth",
        "true_tags" => "/roomba/true_tags",
        "collision" => "/roomba/collision",
        "event" => "/roomba/event",
        "progress" => "/roomba/progress",
        "stats" => "/roomba/stats",
        _ => "/roomba/frame",
    }
}

/// `roomba.<Kind>` schema name of a kind.
fn roomba_schema_name(kind: &'static str) -> &'static str {
    match kind {
        "meta" => "roomba.Meta",
        "detections" => "roomba.Detections",
        "estimate" => "roomba.Estimate",
        "landmarks" => "roomba.Landmarks",
        "command" => "roomba.Command",
        "pwm" => "roomba.Pwm",
        "truth" => "roomba.Truth",
        "true_tags" => "roomba.TrueTags",
        "collision" => "roomba.Collision",
        "event" => "roomba.Event",
        "progress" => "roomba.Progress",
        "stats" => "roomba.Stats",
        _ => "roomba.Frame",
    }
}

/// The JSON Schema of a roomba channel: an object tagged with its kind (numbers are
/// JSON numbers, or the strings "NaN", "inf", "-inf").
fn roomba_schema_text(kind: &str) -> String {
    serde_json::json!({
        "title": format!("roomba.{kind}"),
        "description": "A roomba run-log record; see src/report/runlog.rs",
        "type": "object",
        "properties": { "kind": { "const": kind } },
        "required": ["kind"],
    })
    .to_string()
}

/// A run log read back.
#[derive(Debug, Clone, PartialEq)]
pub struct RunLog {
    /// The file.
    pub path: PathBuf,
    /// Every record of the `/roomba/*` channels, in file order.
    pub records: Vec<Record>,
    /// Why the log ends early (`None`: it ends with its footer). A killed run ends in
    /// the middle of a chunk: everything before that chunk is here.
    pub truncated: Option<String>,
}

/// Reads a run log held in memory.
pub struct RunLogReader {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl RunLogReader {
    /// Read the file at `path`, or `<path>/run.mcap` when `path` is a run directory.
    pub fn open(path: &Path) -> Result<RunLogReader, RunLogError> {
        let file = if path.is_dir() {
            path.join(RUN_LOG_FILE)
        } else {
            path.to_path_buf()
        };
        let bytes = std::fs::read(&file).map_err(|source| RunLogError::Io {
            path: file.clone(),
            source,
        })?;
        Ok(RunLogReader { path: file, bytes })
    }

    /// A reader over bytes already in memory (`path` names them in messages).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> RunLogReader {
        RunLogReader {
            path: path.to_path_buf(),
            bytes,
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every record, and whether the log was cut short. A file that does not start like
    /// an MCAP file is an error; one that stops early is not.
    pub fn read_all(&self) -> Result<RunLog, RunLogError> {
        if self.bytes.len() < mcap::MAGIC.len() || !self.bytes.starts_with(mcap::MAGIC) {
            if self.bytes.is_empty() || mcap::MAGIC.starts_with(&self.bytes) {
                return Ok(RunLog {
                    path: self.path.clone(),
                    records: vec![],
                    truncated: Some(format!(
                        "the file ends after {} bytes, inside the MCAP header",
                        self.bytes.len()
                    )),
                });
            }
            return Err(RunLogError::NotMcap {
                path: self.path.clone(),
                reason: "it does not start with the MCAP magic bytes".into(),
            });
        }
        let stream = mcap::MessageStream::new(&self.bytes).map_err(|e| RunLogError::NotMcap {
            path: self.path.clone(),
            reason: e.to_string(),
        })?;
        let mut records = Vec::new();
        let mut truncated = None;
        for (index, m) in stream.enumerate() {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    truncated = Some(format!(
                        "the log stops after {} records: {e} (the run was killed or the file is damaged)",
                        records.len()
                    ));
                    break;
                }
            };
            if !m.channel.topic.starts_with(ROOMBA_TOPIC_PREFIX) {
                continue;
            }
            let rec: Record = serde_json::from_slice(&m.data).map_err(|e| RunLogError::Decode {
                path: self.path.clone(),
                topic: m.channel.topic.clone(),
                index,
                reason: e.to_string(),
            })?;
            records.push(rec);
        }
        Ok(RunLog {
            path: self.path.clone(),
            records,
            truncated,
        })
    }
}

/// Read the run log at `path` (a `.mcap` file or a run directory).
pub fn read_run_log(path: &Path) -> Result<RunLog, RunLogError> {
    RunLogReader::open(path)?.read_all()
}

/// `YYYY-MM-DDTHH:MM:SSZ` of a wall-clock time (for `Meta::started`).
pub fn iso8601_utc(t: SystemTime) -> String {
    let (y, mo, d, h, mi, s) = civil(t);
    format!("{y:04}-{mo:02}-{d:02}T{h:02}:{mi:02}:{s:02}Z")
}

/// Create a fresh run directory `root/YYYYMMDD-HHMMSS` (with `-2`, `-3`, … when that
/// second is taken) and return the path of its `run.mcap`.
pub fn new_run_dir(root: &Path, t: SystemTime) -> Result<PathBuf, RunLogError> {
    let (y, mo, d, h, mi, s) = civil(t);
    let base = format!("{y:04}{mo:02}{d:02}-{h:02}{mi:02}{s:02}");
    std::fs::create_dir_all(root).map_err(|source| RunLogError::Io {
        path: root.to_path_buf(),
        source,
    })?;
    for n in 1u32.. {
        let name = if n == 1 {
            base.clone()
        } else {
            format!("{base}-{n}")
        };
        let dir = root.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir.join(RUN_LOG_FILE)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(source) => return Err(RunLogError::Io { path: dir, source }),
        }
    }
    Err(RunLogError::Io {
        path: root.to_path_buf(),
        source: std::io::Error::other("no free run directory name"),
    })
}

/// UTC calendar fields of `t` (days-from-civil inverse, proleptic Gregorian).
fn civil(t: SystemTime) -> (i64, u32, u32, u32, u32, u32) {
    let secs = t
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let days = secs.div_euclid(86_400);
    let sod = secs.rem_euclid(86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (
        y,
        m,
        d,
        (sod / 3600) as u32,
        (sod % 3600 / 60) as u32,
        (sod % 60) as u32,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn civil_dates() {
        assert_eq!(iso8601_utc(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        let t = UNIX_EPOCH + Duration::from_secs(951_782_400 + 3661); // 2000-02-29
        assert_eq!(iso8601_utc(t), "2000-02-29T01:01:01Z");
        let t = UNIX_EPOCH + Duration::from_secs(1798761599); // 2026-12-31 23:59:59
        assert_eq!(iso8601_utc(t), "2026-12-31T23:59:59Z");
    }

    #[test]
    fn run_dirs_do_not_collide() {
        let d = tempfile::tempdir().unwrap();
        let t = UNIX_EPOCH + Duration::from_secs(1798761599);
        let a = new_run_dir(d.path(), t).unwrap();
        let b = new_run_dir(d.path(), t).unwrap();
        assert!(a.ends_with("20261231-235959/run.mcap"), "{a:?}");
        assert!(b.ends_with("20261231-235959-2/run.mcap"), "{b:?}");
    }

    #[test]
    fn options_are_checked() {
        let bad = RunLogOptions {
            flush_every_records: 0,
            ..RunLogOptions::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("got 0"));
        let bad = RunLogOptions {
            flush_every_s: -1.0,
            ..RunLogOptions::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("-1"));
    }

    #[test]
    fn writing_after_finish_is_an_error_not_a_panic() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.mcap");
        let mut w = RunLogWriter::create(&p, RunLogOptions::default()).unwrap();
        w.write(&Record::Truth {
            t: 0.0,
            pose: Pose2::identity(),
        })
        .unwrap();
        w.finish_in_place().unwrap();
        let e = w.write(&Record::Truth {
            t: 0.1,
            pose: Pose2::identity(),
        });
        assert!(matches!(e, Err(RunLogError::Closed { .. })), "{e:?}");
        assert!(matches!(w.flush(), Err(RunLogError::Closed { .. })));
    }

    #[test]
    fn writer_can_move_to_a_recorder_thread() {
        fn send<T: Send>() {}
        send::<RunLogWriter>();
    }

    #[test]
    fn meta_from_files_reads_the_texts() {
        let d = tempfile::tempdir().unwrap();
        let (c, p) = (d.path().join("c.toml"), d.path().join("p.csv"));
        std::fs::write(&c, "[world]\n").unwrap();
        std::fs::write(&p, "x,y,theta\n").unwrap();
        let m = Record::meta_from_files(
            &c,
            &p,
            Some(&d.path().join("none")),
            "sim",
            Some(3),
            UNIX_EPOCH,
        )
        .unwrap();
        assert_eq!(
            m,
            Record::Meta {
                config_toml: "[world]\n".into(),
                plan_csv: "x,y,theta\n".into(),
                camera_toml: String::new(),
                mode: "sim".into(),
                seed: Some(3),
                started: "1970-01-01T00:00:00Z".into(),
                motors_toml: String::new(),
                start: None,
                randomized: None,
                resumed: None,
            }
        );
        let e = Record::meta_from_files(&p.with_extension("x"), &p, None, "sim", None, UNIX_EPOCH);
        assert!(matches!(e, Err(RunLogError::Io { .. })));
    }

    #[test]
    fn frames_are_downsampled_png() {
        let img = opencv::core::Mat::new_rows_cols_with_default(
            480,
            640,
            opencv::core::CV_8UC3,
            opencv::core::Scalar::all(128.0),
        )
        .unwrap();
        match frame_record(2.0, &img, 320).unwrap() {
            Record::Frame {
                t,
                width,
                height,
                png,
            } => {
                assert_eq!((t, width, height), (2.0, 320, 240));
                assert!(png.starts_with(b"\x89PNG"));
            }
            other => panic!("{other:?}"),
        }
        let empty = opencv::core::Mat::default();
        assert!(matches!(
            frame_record(0.0, &empty, 320),
            Err(RunLogError::Image { .. })
        ));
    }

    #[test]
    fn not_mcap_is_an_error() {
        let r = RunLogReader::from_bytes(Path::new("x"), b"hello world, not mcap".to_vec());
        assert!(matches!(r.read_all(), Err(RunLogError::NotMcap { .. })));
    }
}
