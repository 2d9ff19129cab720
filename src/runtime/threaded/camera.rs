//! The camera stage: read frames, reject duplicate or backward stamps, and close and
//! reopen a lost or failing source with bounded exponential backoff on the pipeline
//! clock; its warnings are rate-limited (a camera unplugged for an hour logs a few
//! lines, not thousands).

use super::channels::{FrameArrival, Newest};
use super::stage::{warn, StageEnv, StageReport};
use super::POLL;
use crate::hw::camera::{CameraError, Frame, FrameSource};
use crate::runlog::sink::{event, Sink};
use crate::runtime::PipelineError;
use crate::time::{Stamped, Time};

/// First and largest pause before reopening a camera that failed, s (pipeline clock);
/// the pause doubles with each failure until a frame arrives.
pub(super) const CAMERA_BACKOFF: (f64, f64) = (0.2, 3.0);

/// At most this many camera warnings in any [`WARN_WINDOW`]; the rest are counted
/// and their number given with the next warning that is let through.
pub(super) const WARN_BURST: usize = 3;

/// The window of [`WARN_BURST`], s (pipeline clock).
pub(super) const WARN_WINDOW: f64 = 30.0;

/// What the camera stage is given.
pub(super) struct CameraLoop<'a> {
    /// Clock, shutdown, faults.
    pub env: StageEnv<'a>,
    /// To the detector (the newest frames kept).
    pub frames: Newest<Stamped<Frame>>,
    /// Where each frame's arrival is noted for the EKF's stall watch.
    pub arrival: &'a FrameArrival,
}

/// Bounded exponential backoff: `next` gives the pause before the next attempt.
#[derive(Debug, Clone, Copy)]
struct Backoff {
    /// The pause `next` gives next, s.
    pause: f64,
}

impl Backoff {
    /// At the first pause.
    fn new() -> Self {
        Self {
            pause: CAMERA_BACKOFF.0,
        }
    }
    /// The pause before the next attempt; the one after is twice as long (bounded).
    fn next(&mut self) -> f64 {
        let p = self.pause;
        self.pause = (self.pause * 2.0).min(CAMERA_BACKOFF.1);
        p
    }
}

/// Lets at most [`WARN_BURST`] warnings through in any [`WARN_WINDOW`].
#[derive(Debug, Default)]
struct WarnLimiter {
    /// When the warnings let through in the window were given.
    recent: Vec<Time>,
    /// Warnings held back since the last one let through.
    suppressed: u64,
}

impl WarnLimiter {
    /// Put warning `text` at `t` into `sink` unless too many went recently.
    fn warn(&mut self, sink: &mut dyn Sink, t: Time, text: &str) {
        self.recent.retain(|&r| t - r < WARN_WINDOW);
        if self.recent.len() >= WARN_BURST {
            self.suppressed += 1;
            return;
        }
        self.recent.push(t);
        let text = match std::mem::take(&mut self.suppressed) {
            0 => text.to_string(),
            n => format!("{text} ({n} similar camera warnings suppressed)"),
        };
        tracing::warn!("{text}");
        sink.put(warn(t, &text));
    }
}

/// The camera stage: frames from the source `open` gives until the run ends or the
/// source does.
pub(super) fn camera_loop(
    ctx: &CameraLoop<'_>,
    mut open: Box<dyn FnMut() -> Result<Box<dyn FrameSource>, CameraError> + Send>,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let CameraLoop {
        env: StageEnv {
            tb,
            shutdown,
            faults,
        },
        frames,
        arrival,
    } = ctx;
    let mut rep = StageReport::default();
    let mut source: Option<Box<dyn FrameSource>> = None;
    let mut backoff = Backoff::new();
    let mut warns = WarnLimiter::default();
    // When to try opening again (None: now); set after every failure.
    let mut retry_at: Option<Time> = None;
    let mut opened_before = false;
    let mut last_stamp = f64::NEG_INFINITY;
    while !shutdown.requested() {
        faults.check("camera", tb.now())?;
        let src = match source.as_mut() {
            Some(s) => s,
            None => {
                if let Some(until) = retry_at {
                    while !shutdown.requested() && tb.now() < until {
                        std::thread::sleep(tb.wall_until(until).min(POLL));
                    }
                    if shutdown.requested() {
                        break;
                    }
                }
                match open() {
                    Ok(s) => {
                        retry_at = None;
                        rep.count("camera_opens");
                        if opened_before {
                            rep.count("camera_reopens");
                            sink.put(event(tb.now(), "camera reopened"));
                        }
                        opened_before = true;
                        source.insert(s)
                    }
                    Err(e) => {
                        rep.count("camera_open_failures");
                        let pause = backoff.next();
                        let now = tb.now();
                        warns.warn(sink, now, &format!("{e}; retrying in {pause:.1} s"));
                        retry_at = Some(now + pause);
                        continue;
                    }
                }
            }
        };
        match src.next_frame() {
            Ok(Some(f)) => {
                if f.stamp.is_nan() || f.stamp <= last_stamp {
                    rep.count("frames_bad_stamp");
                    continue;
                }
                last_stamp = f.stamp;
                backoff = Backoff::new();
                arrival.set(tb.now());
                rep.count("frames");
                frames.push(f);
            }
            Ok(None) => {
                sink.put(event(tb.now(), "camera: end of the frame source"));
                break;
            }
            Err(e @ (CameraError::Timeout { .. } | CameraError::Stalled { .. })) => {
                rep.count("camera_stalls");
                warns.warn(sink, tb.now(), &e.to_string());
            }
            Err(e @ CameraError::BadFrame { .. }) => {
                rep.count("camera_bad_frames");
                tracing::warn!("{e}");
            }
            Err(e) => {
                // Lost, or anything else the source cannot recover from by itself:
                // close it and open it again after a pause.
                rep.count(if matches!(e, CameraError::Lost { .. }) {
                    "camera_lost"
                } else {
                    "camera_errors"
                });
                source = None;
                let pause = backoff.next();
                let now = tb.now();
                warns.warn(sink, now, &format!("{e}; reopening in {pause:.1} s"));
                retry_at = Some(now + pause);
            }
        }
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::super::faults::StageFaults;
    use super::super::shutdown::Shutdown;
    use super::super::timebase::Timebase;
    use super::*;
    use crate::runlog::{Level, Record};
    use crate::time::{Clock, SimClock};
    use opencv::core::Mat;
    use std::sync::{Arc, Mutex};
    use std::time::Duration;

    /// A simulated clock that jumps to any time a stage waits for: a stage that waits
    /// moves time on, one that busy-loops does not (and is caught by the call counts).
    struct Jumping(SimClock);

    impl Timebase for Jumping {
        fn now(&self) -> Time {
            self.0.now()
        }
        fn wall_until(&self, t: Time) -> Duration {
            // A nanosecond past `t`: the clock counts whole nanoseconds.
            self.0.set(t + 1e-9);
            Duration::ZERO
        }
    }

    /// What the test sources saw: each open attempt's time, frame reads on a lost
    /// device.
    #[derive(Default)]
    struct Seen {
        opens: Vec<Time>,
        lost_reads: u32,
    }

    /// A device that vanished: every grab fails at once, as OpenCV's V4L2 backend's.
    struct Vanished(Arc<Mutex<Seen>>);

    impl FrameSource for Vanished {
        fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
            self.0.lock().unwrap().lost_reads += 1;
            Err(CameraError::Lost {
                source_name: "/dev/video0".into(),
                reason: "grab failed at once".into(),
            })
        }
    }

    /// A working camera: one frame per 1/30 s of the clock, `left` frames, then the
    /// end of the source.
    struct Working {
        clock: SimClock,
        seq: u64,
        left: u32,
    }

    impl FrameSource for Working {
        fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
            if self.left == 0 {
                return Ok(None);
            }
            self.left -= 1;
            self.clock.advance(1.0 / 30.0);
            self.seq += 1;
            Ok(Some(Stamped::new(
                self.clock.now(),
                Frame {
                    seq: self.seq,
                    image: Mat::default(),
                },
            )))
        }
    }

    #[test]
    fn a_vanished_camera_is_reopened_with_backoff_and_few_warnings() {
        let clock = SimClock::new();
        let tb = Jumping(clock.clone());
        let shutdown = Shutdown::default();
        let faults = StageFaults::default();
        let (frames, rx) = Newest::new(4);
        let arrival = FrameArrival::default();
        let ctx = CameraLoop {
            env: StageEnv {
                tb: &tb,
                shutdown: &shutdown,
                faults: &faults,
            },
            frames,
            arrival: &arrival,
        };
        // Works for 30 frames, is unplugged (the open source fails at once, the device
        // cannot be opened) for 100 s, is plugged back in and works for 30 frames.
        let seen = Arc::new(Mutex::new(Seen::default()));
        let s = seen.clone();
        let c = clock.clone();
        let unplugged = 1.0;
        let back = unplugged + 100.0;
        let open = Box::new(move || -> Result<Box<dyn FrameSource>, CameraError> {
            let now = c.now();
            let n = {
                let mut g = s.lock().unwrap();
                g.opens.push(now);
                g.opens.len()
            };
            if n == 1 {
                return Ok(Box::new(Working {
                    clock: c.clone(),
                    seq: 0,
                    left: 30,
                }));
            }
            if now < back {
                return if n == 2 {
                    // Still there when the loss is first noticed.
                    Ok(Box::new(Vanished(s.clone())))
                } else {
                    Err(CameraError::Open {
                        source_name: "/dev/video0".into(),
                        reason: "VideoCapture(V4L2) did not open".into(),
                    })
                };
            }
            Ok(Box::new(Working {
                clock: c.clone(),
                seq: 1000,
                left: 30,
            }))
        });
        let mut sink: Vec<Record> = Vec::new();
        // The first source, after its 30 frames, fails at once as the unplugged
        // device would (a source that ends would end the stage).
        let mut first_done = false;
        let s2 = seen.clone();
        let wrapped = Box::new(move || -> Result<Box<dyn FrameSource>, CameraError> {
            let src = open()?;
            if !first_done {
                first_done = true;
                return Ok(Box::new(ThenLost {
                    inner: src,
                    seen: s2.clone(),
                }));
            }
            Ok(src)
        });
        let rep = camera_loop(&ctx, wrapped, &mut sink).unwrap();
        let seen = seen.lock().unwrap();
        assert_eq!(rx.try_iter().count(), 4, "the newest frames are queued");
        assert_eq!(rep.counters.get("frames"), Some(&60));
        // Opens: the first, the vanished one, then failures until the device is back.
        let t = &seen.opens;
        assert!(t.len() > 5, "{t:?}");
        assert_eq!(rep.counters.get("camera_opens"), Some(&3), "{t:?}");
        assert_eq!(rep.counters.get("camera_reopens"), Some(&2));
        // Each lost device was read once, then closed (no retry loop on it).
        assert_eq!(seen.lost_reads, 2);
        assert_eq!(rep.counters.get("camera_lost"), Some(&2));
        // Backoff on the simulated clock: lost at 1 s (after 30 frames), reopened
        // 0.2 s later, then 0.4, 0.8, 1.6 and 3.0 s at most between attempts.
        assert!((t[1] - (unplugged + 0.2)).abs() < 1e-6, "{t:?}");
        let gaps: Vec<f64> = t.windows(2).skip(1).map(|w| w[1] - w[0]).collect();
        let want = [0.4, 0.8, 1.6, 3.0, 3.0];
        for (g, w) in gaps.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "gaps {gaps:?}");
        }
        assert!(gaps.iter().all(|g| *g <= 3.0 + 1e-6), "{gaps:?}");
        // Not a busy loop: about one attempt per 3 s over the 100 s outage.
        let attempts = t.iter().filter(|&&x| x > unplugged && x < back).count();
        assert!((30..=40).contains(&attempts), "{attempts} attempts");
        assert!(*t.last().unwrap() - back < 3.0 + 1e-6);
        // Rate-limited warnings: at most WARN_BURST per WARN_WINDOW of the outage.
        let warnings: Vec<&str> = sink
            .iter()
            .filter_map(|r| match r {
                Record::Event {
                    level: Level::Warn,
                    text,
                    ..
                } => Some(text.as_str()),
                _ => None,
            })
            .collect();
        let windows = (100.0 / WARN_WINDOW).ceil() as usize + 1;
        assert!(
            warnings.len() >= WARN_BURST && warnings.len() <= WARN_BURST * windows,
            "{} warnings: {warnings:?}",
            warnings.len()
        );
        assert!(warnings[0].contains("lost") && warnings[0].contains("reopening"));
        assert!(
            warnings.iter().any(|w| w.contains("suppressed")),
            "{warnings:?}"
        );
    }

    /// A source that, at its end, behaves as a device unplugged mid-run would: the
    /// next read fails at once.
    struct ThenLost {
        inner: Box<dyn FrameSource>,
        seen: Arc<Mutex<Seen>>,
    }

    impl FrameSource for ThenLost {
        fn next_frame(&mut self) -> Result<Option<Stamped<Frame>>, CameraError> {
            match self.inner.next_frame()? {
                Some(f) => Ok(Some(f)),
                None => Vanished(self.seen.clone()).next_frame(),
            }
        }
    }
}
