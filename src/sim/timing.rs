//! When a simulated camera frame is stamped and delivered, and whether it is lost: the
//! stamp is off the true mid-exposure by a fixed offset plus jitter, the delay from
//! stamp to delivery is drawn per frame (gamma distributed around the mean `delay`,
//! delivered in order), and frames are lost independently (`faults.drop_frames`) and
//! in bursts (a Gilbert-Elliott channel: a burst starts with `burst_start` per frame
//! and lasts `burst_length` frames on average).

use super::config::SimParams;
use super::noise::{self, NoiseSource};
use crate::time::Time;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Gamma};

/// Smallest step between two stamps, s: stamps stay strictly increasing under jitter.
const MIN_STAMP_STEP: f64 = 1e-6;

/// The fate of one capture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Capture {
    /// Delivered: the stamp it carries and when it reaches the consumer, s.
    Delivered {
        /// The stamp (what the runtime believes is the capture time), s.
        stamp: Time,
        /// Delivery time, s.
        delivery: Time,
    },
    /// Lost to the independent frame-drop fault.
    Dropped,
    /// Lost in a burst.
    Burst,
}

/// Per-frame stamp, delay and loss decisions, deterministic per seed.
#[derive(Debug, Clone)]
pub struct FrameTiming {
    /// Stamp minus the capture instant, before jitter, s.
    offset: f64,
    /// Stamp jitter, s (1 sigma).
    jitter: f64,
    /// Mean delay, s.
    delay: f64,
    /// Per-frame delay distribution (`None`: the constant `delay`).
    delay_dist: Option<Gamma<f64>>,
    /// Independent drop probability.
    drop_p: f64,
    /// Burst start probability per frame.
    burst_start: f64,
    /// Probability that a burst ends after each lost frame (1 / mean length).
    burst_end: f64,
    /// In a burst now.
    in_burst: bool,
    /// Independent drop decisions (the `faults.drop_frames` stream, as before).
    drop_rng: ChaCha8Rng,
    /// Burst decisions.
    burst_rng: ChaCha8Rng,
    /// Stamp jitter and delay draws.
    timing_rng: ChaCha8Rng,
    /// The last stamp given, s.
    last_stamp: Option<Time>,
    /// The last delivery time given, s (deliveries keep capture order).
    last_delivery: Time,
}

impl FrameTiming {
    /// The timing of `[sim]`: `exposure` ends at each capture instant, so the stamp is
    /// `capture - exposure / 2 + stamp_offset + jitter`.
    pub fn new(params: &SimParams) -> Self {
        let c = &params.camera_truth;
        let sd = c.delay_jitter.min(params.delay);
        let delay_dist = if sd > 0.0 && params.delay > 0.0 {
            let shape = (params.delay / sd).powi(2);
            Gamma::new(shape, sd * sd / params.delay).ok()
        } else {
            None
        };
        Self {
            offset: c.stamp_offset - 0.5 * c.exposure,
            jitter: c.stamp_jitter,
            delay: params.delay,
            delay_dist,
            drop_p: params.faults.drop_frames,
            burst_start: c.burst_start,
            burst_end: 1.0 / c.burst_length,
            in_burst: false,
            drop_rng: noise::rng(params.seed, NoiseSource::FrameDrops),
            burst_rng: noise::rng(params.seed, NoiseSource::FrameBursts),
            timing_rng: noise::rng(params.seed, NoiseSource::FrameTiming),
            last_stamp: None,
            last_delivery: f64::NEG_INFINITY,
        }
    }

    /// Decide the capture whose exposure ends at `t`.
    pub fn capture(&mut self, t: Time) -> Capture {
        if self.drop_p > 0.0 && self.drop_rng.gen::<f64>() < self.drop_p {
            return Capture::Dropped;
        }
        if self.burst_start > 0.0 {
            if self.in_burst {
                if self.burst_rng.gen::<f64>() < self.burst_end {
                    self.in_burst = false;
                }
            } else if self.burst_rng.gen::<f64>() < self.burst_start {
                self.in_burst = true;
            }
            if self.in_burst {
                return Capture::Burst;
            }
        }
        let mut stamp = t + self.offset;
        if self.jitter > 0.0 {
            stamp += self.jitter * noise::normal(&mut self.timing_rng);
        }
        if let Some(last) = self.last_stamp {
            stamp = stamp.max(last + MIN_STAMP_STEP);
        }
        self.last_stamp = Some(stamp);
        let delay = match &self.delay_dist {
            Some(d) => d.sample(&mut self.timing_rng),
            None => self.delay,
        };
        let delivery = (stamp + delay).max(self.last_delivery);
        self.last_delivery = delivery;
        Capture::Delivered { stamp, delivery }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::Section;
    use crate::sim::RawSim;

    fn timing(extra: &str) -> FrameTiming {
        let raw: RawSim = toml::from_str(extra).unwrap();
        FrameTiming::new(&raw.validate().unwrap())
    }

    /// Captures at 10 Hz for `n` frames.
    fn run(t: &mut FrameTiming, n: usize) -> Vec<(f64, Capture)> {
        (0..n)
            .map(|k| {
                let at = 0.1 * k as f64;
                (at, t.capture(at))
            })
            .collect()
    }

    #[test]
    fn all_off_is_the_exact_capture_time_and_the_constant_delay() {
        let mut t = timing(
            "stamp_offset = 0.0\nstamp_jitter = 0.0\ndelay_jitter = 0.0\nexposure = 0.0\n\
             burst_start = 0.0\n",
        );
        for (at, c) in run(&mut t, 50) {
            assert_eq!(
                c,
                Capture::Delivered {
                    stamp: at,
                    delivery: at + 0.9
                }
            );
        }
    }

    #[test]
    fn stamps_are_offset_from_the_exposure_with_jitter() {
        let mut t = timing(
            "stamp_offset = 0.02\nstamp_jitter = 0.004\nexposure = 0.01\nburst_start = 0.0\n",
        );
        let err: Vec<f64> = run(&mut t, 4000)
            .into_iter()
            .filter_map(|(at, c)| match c {
                Capture::Delivered { stamp, .. } => Some(stamp - (at - 0.005)),
                _ => None,
            })
            .collect();
        let n = err.len() as f64;
        let mean = err.iter().sum::<f64>() / n;
        let sd = (err.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!((mean - 0.02).abs() < 3e-4, "mean offset {mean}");
        assert!((sd - 0.004).abs() < 4e-4, "jitter {sd}");
    }

    #[test]
    fn the_delay_varies_per_frame_around_its_mean_and_keeps_order() {
        let mut t = timing("delay = 0.9\ndelay_jitter = 0.08\nburst_start = 0.0\n");
        let d: Vec<(f64, f64)> = run(&mut t, 5000)
            .into_iter()
            .filter_map(|(_, c)| match c {
                Capture::Delivered { stamp, delivery } => Some((stamp, delivery)),
                _ => None,
            })
            .collect();
        let delays: Vec<f64> = d.iter().map(|(s, dl)| dl - s).collect();
        let n = delays.len() as f64;
        let mean = delays.iter().sum::<f64>() / n;
        let sd = (delays.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
        // In-order delivery only ever lengthens a delay a little (a frame waits for a
        // slower one before it): the mean stays within ~1.5 % of `delay`.
        assert!((0.895..0.915).contains(&mean), "mean delay {mean}");
        assert!(sd > 0.05 && sd < 0.09, "delay spread {sd}");
        assert!(delays.iter().all(|x| *x > 0.0));
        assert!(d.windows(2).all(|w| w[1].1 >= w[0].1), "delivered in order");
    }

    #[test]
    fn frames_are_lost_in_bursts_of_the_configured_mean_length() {
        let mut t = timing("burst_start = 0.02\nburst_length = 5.0\n");
        let lost: Vec<bool> = run(&mut t, 200_000)
            .into_iter()
            .map(|(_, c)| c == Capture::Burst)
            .collect();
        let mut runs = Vec::new();
        let mut k = 0usize;
        for l in &lost {
            if *l {
                k += 1;
            } else if k > 0 {
                runs.push(k);
                k = 0;
            }
        }
        let mean = runs.iter().sum::<usize>() as f64 / runs.len() as f64;
        assert!((mean - 5.0).abs() < 0.25, "mean burst length {mean}");
        // A burst starts from 2 % of the good frames.
        let good = lost.iter().filter(|l| !**l).count() as f64;
        let rate = runs.len() as f64 / good;
        assert!((rate - 0.02).abs() < 0.002, "burst start rate {rate}");
        assert!(runs.iter().any(|r| *r >= 10), "long bursts happen");
    }
}
