//! `--randomize R` (domain randomization): every mismatch of the simulator's truth
//! (motors, geometry, floor and rug, camera intrinsics, mount and timing, losses,
//! detection errors) drawn uniformly from its documented randomization range with the
//! seed R, independent of the noise seed; the placement and survey errors are drawn
//! with R too, within the realistic bounds (5 cm and 5 deg, 2 cm and 2 deg). The draw is reported as a `[sim]`
//! TOML block, which reproduces it when pasted into a config.

use super::config::{Rug, SimParams};
use super::noise::{self, NoiseSource};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::fmt::Write as _;

/// Randomization range of each wheel's gain, rad/s per PWM.
pub const GAIN: (f64, f64) = (0.05, 0.075);
/// ... of each deadband, PWM.
pub const DEADBAND: (f64, f64) = (30.0, 55.0);
/// ... of each breakaway above its deadband, PWM.
pub const BREAKAWAY_ABOVE: (f64, f64) = (0.0, 20.0);
/// ... of each time constant, s.
pub const TIME_CONSTANT: (f64, f64) = (0.07, 0.15);
/// ... of each reverse-over-forward gain.
pub const REVERSE_GAIN: (f64, f64) = (0.9, 1.1);
/// ... of the saturation.
pub const SATURATION: (f64, f64) = (0.0, 0.3);
/// ... of the battery sag, per hour.
pub const BATTERY_SAG: (f64, f64) = (0.0, 0.15);
/// ... of each radius error.
pub const RADIUS_ERROR: (f64, f64) = (-0.02, 0.02);
/// ... of the wheel radius, m.
pub const WHEEL_RADIUS: (f64, f64) = (0.029, 0.0315);
/// ... of the half length, m.
pub const HALF_LENGTH: (f64, f64) = (0.064, 0.069);
/// ... of the half width, m.
pub const HALF_WIDTH: (f64, f64) = (0.053, 0.059);
/// ... of the slip, forward, strafe, yaw.
pub const SLIP: [(f64, f64); 3] = [(0.02, 0.08), (0.05, 0.15), (0.03, 0.1)];
/// ... of the rug's sides, m (placed anywhere in the room).
pub const RUG_SIDE: (f64, f64) = (0.5, 1.0);
/// ... of the rug's extra slip.
pub const RUG_SLIP: [(f64, f64); 3] = [(0.0, 0.15), (0.0, 0.2), (0.0, 0.15)];
/// ... of the intrinsics errors: fx (fraction), fy's error less fx's (fraction), cx,
/// cy (px): what a chessboard calibration (`roomba calibrate camera`) leaves. It fits
/// the focal length to a per cent or two, but fx and fy together: their ratio (the
/// pixels' aspect) to a few tenths of a per cent. Drawn apart (fx and fy each
/// +-1.5 %, up to 3 % between them) they tilt a head-on tag by 2-4 degrees, which
/// the motor calibration took for a base curving 0.3 rad/m (docs/benchmarks.md, "The
/// camera's aspect and the check drive"); wider is a camera to calibrate again (the
/// same file measures what twice the focal and centre ranges cost).
pub const INTRINSICS_ERROR: [(f64, f64); 4] =
    [(-0.015, 0.015), (-0.003, 0.003), (-4.0, 4.0), (-4.0, 4.0)];
/// ... of the distortion errors (the same calibration's).
pub const DISTORTION_ERROR: [(f64, f64); 5] = [
    (-0.025, 0.025),
    (-0.01, 0.01),
    (-0.001, 0.001),
    (-0.001, 0.001),
    (0.0, 0.0),
];
/// ... of the mount errors: x, y, z (m), roll, pitch, yaw (rad): a camera mount
/// measured with a ruler and a square.
pub const MOUNT_ERROR: [(f64, f64); 6] = [
    (-0.005, 0.005),
    (-0.005, 0.005),
    (-0.005, 0.005),
    (-0.01, 0.01),
    (-0.02, 0.02),
    (-0.015, 0.015),
];
/// ... of the stamp offset, s.
pub const STAMP_OFFSET: (f64, f64) = (0.0, 0.03);
/// ... of the stamp jitter, s.
pub const STAMP_JITTER: (f64, f64) = (0.0, 0.006);
/// ... of the delay jitter, s.
pub const DELAY_JITTER: (f64, f64) = (0.0, 0.1);
/// ... of the burst start probability.
pub const BURST_START: (f64, f64) = (0.0, 0.03);
/// ... of the mean burst length, frames.
pub const BURST_LENGTH: (f64, f64) = (1.0, 6.0);
/// ... of the exposure, s.
pub const EXPOSURE: (f64, f64) = (0.004, 0.02);
/// ... of the miss rate.
pub const MISS_RATE: (f64, f64) = (0.0, 0.05);
/// ... of the false detection rate.
pub const FALSE_RATE: (f64, f64) = (0.0, 0.01);
/// ... of the wrong decode rate.
pub const WRONG_ID_RATE: (f64, f64) = (0.0, 0.01);
/// The bounds of the hand placement error under randomization: [distance m, yaw rad]
/// (the realistic ones, whatever `[sim] placement_error` says).
pub const PLACEMENT_ERROR: [f64; 2] = [0.05, 0.087];
/// ... and of the tags' survey errors: [along the wall m, yaw rad].
pub const TAG_SURVEY_ERROR: [f64; 2] = [0.02, 0.035];

fn draw(rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)) -> f64 {
    if hi > lo {
        rng.gen_range(lo..=hi)
    } else {
        lo
    }
}

fn list(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| format!("{}", round(*x))).collect();
    format!("[{}]", items.join(", "))
}

/// Six significant digits: short and exact enough to reproduce the run.
fn round(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let scale = 10f64.powi(5 - x.abs().log10().floor() as i32);
    (x * scale).round() / scale
}

/// Draw every mismatch of `params` with the seed `r` for a room of `width` x `height`
/// m; returns the draw as a `[sim]` TOML block. The values written are the values
/// used (rounded to six digits first).
pub fn randomize(params: &mut SimParams, r: u64, width: f64, height: f64) -> String {
    let mut rng = noise::rng(r, NoiseSource::Randomize);
    let g = &mut rng;
    let mut wheels = params.wheels;
    for w in wheels.iter_mut() {
        w.gain = round(draw(g, GAIN));
        w.deadband = round(draw(g, DEADBAND));
        w.breakaway = round(w.deadband + draw(g, BREAKAWAY_ABOVE));
        w.time_constant = round(draw(g, TIME_CONSTANT));
        w.reverse_gain = round(draw(g, REVERSE_GAIN));
        w.radius_error = round(draw(g, RADIUS_ERROR));
    }
    params.wheels = wheels;
    params.saturation = round(draw(g, SATURATION));
    params.battery_sag = round(draw(g, BATTERY_SAG));
    params.wheel_radius = round(draw(g, WHEEL_RADIUS));
    params.half_length = round(draw(g, HALF_LENGTH));
    params.half_width = round(draw(g, HALF_WIDTH));
    params.slip = SLIP.map(|s| round(draw(g, s)));
    let (sx, sy) = (draw(g, RUG_SIDE).min(width), draw(g, RUG_SIDE).min(height));
    let (x0, y0) = (draw(g, (0.0, width - sx)), draw(g, (0.0, height - sy)));
    params.rug = Some(Rug {
        min: [round(x0), round(y0)],
        max: [round(x0 + sx), round(y0 + sy)],
        slip: RUG_SLIP.map(|s| round(draw(g, s))),
    });
    let c = &mut params.camera_truth;
    let [fx, aspect, cx, cy] = INTRINSICS_ERROR.map(|s| draw(g, s));
    c.intrinsics_error = [fx, fx + aspect, cx, cy].map(round);
    c.distortion_error = DISTORTION_ERROR.map(|s| round(draw(g, s)));
    c.mount_error = MOUNT_ERROR.map(|s| round(draw(g, s)));
    c.stamp_offset = round(draw(g, STAMP_OFFSET));
    c.stamp_jitter = round(draw(g, STAMP_JITTER));
    c.delay_jitter = round(draw(g, DELAY_JITTER));
    c.burst_start = round(draw(g, BURST_START));
    c.burst_length = round(draw(g, BURST_LENGTH));
    c.exposure = round(draw(g, EXPOSURE));
    let d = &mut params.detection;
    d.miss_rate = round(draw(g, MISS_RATE));
    d.false_rate = round(draw(g, FALSE_RATE));
    d.wrong_id_rate = round(draw(g, WRONG_ID_RATE));
    let pl = &mut params.placement;
    [pl.start_xy, pl.start_yaw] = PLACEMENT_ERROR;
    [pl.tag_xy, pl.tag_yaw] = TAG_SURVEY_ERROR;
    params.mismatch_seed = Some(r);
    describe(params, r)
}

/// The mismatches of `params` as a `[sim]` TOML block headed by `--randomize r`.
pub fn describe(params: &SimParams, r: u64) -> String {
    let w = &params.wheels;
    let per = |f: fn(&super::WheelTruth) -> f64| list(&w.iter().map(f).collect::<Vec<_>>());
    let c = &params.camera_truth;
    let d = &params.detection;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# --randomize {r}: the simulated robot, camera and room"
    );
    let _ = writeln!(out, "[sim]");
    let _ = writeln!(out, "gain = {}", per(|w| w.gain));
    let _ = writeln!(out, "deadband = {}", per(|w| w.deadband));
    let _ = writeln!(out, "breakaway = {}", per(|w| w.breakaway));
    let _ = writeln!(out, "time_constant = {}", per(|w| w.time_constant));
    let _ = writeln!(out, "reverse_gain = {}", per(|w| w.reverse_gain));
    let _ = writeln!(out, "radius_error = {}", per(|w| w.radius_error));
    let _ = writeln!(
        out,
        "saturation = {}\nbattery_sag = {}",
        round(params.saturation),
        round(params.battery_sag)
    );
    let _ = writeln!(
        out,
        "wheel_radius = {}\nhalf_length = {}\nhalf_width = {}",
        round(params.wheel_radius),
        round(params.half_length),
        round(params.half_width)
    );
    let _ = writeln!(out, "slip = {}", list(&params.slip));
    match &params.rug {
        Some(rug) => {
            let _ = writeln!(
                out,
                "rug = {}\nrug_slip = {}",
                list(&[rug.min[0], rug.min[1], rug.max[0], rug.max[1]]),
                list(&rug.slip)
            );
        }
        None => {
            let _ = writeln!(out, "rug = []");
        }
    }
    let _ = writeln!(out, "intrinsics_error = {}", list(&c.intrinsics_error));
    let _ = writeln!(out, "distortion_error = {}", list(&c.distortion_error));
    let _ = writeln!(out, "mount_error = {}", list(&c.mount_error));
    let _ = writeln!(
        out,
        "stamp_offset = {}\nstamp_jitter = {}\ndelay_jitter = {}",
        round(c.stamp_offset),
        round(c.stamp_jitter),
        round(c.delay_jitter)
    );
    let _ = writeln!(
        out,
        "burst_start = {}\nburst_length = {}\nexposure = {}",
        round(c.burst_start),
        round(c.burst_length),
        round(c.exposure)
    );
    let _ = writeln!(
        out,
        "miss_rate = {}\nfalse_rate = {}\nwrong_id_rate = {}",
        round(d.miss_rate),
        round(d.false_rate),
        round(d.wrong_id_rate)
    );
    let pl = &params.placement;
    let _ = writeln!(
        out,
        "placement_error = {}\ntag_survey_error = {}",
        list(&[pl.start_xy, pl.start_yaw]),
        list(&[pl.tag_xy, pl.tag_yaw])
    );
    let _ = write!(
        out,
        "# placement and survey errors drawn with seed {}",
        params.mismatch_seed()
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::Section;
    use crate::sim::RawSim;

    fn params(seed: u64) -> SimParams {
        let mut p = RawSim::default().validate().unwrap();
        p.seed = seed;
        p
    }

    #[test]
    fn same_r_same_draw_other_r_other_draw_independent_of_the_seed() {
        let (mut a, mut b, mut c, mut d) = (params(1), params(99), params(1), params(1));
        let ta = randomize(&mut a, 5, 2.5, 2.5);
        let tb = randomize(&mut b, 5, 2.5, 2.5);
        let tc = randomize(&mut c, 6, 2.5, 2.5);
        assert_eq!(ta, tb, "the noise seed does not change the draw");
        assert_eq!(a.wheels, b.wheels);
        assert_eq!(a.camera_truth, b.camera_truth);
        assert_ne!(ta, tc);
        assert_ne!(a.wheels, c.wheels);
        // The placement and survey draws follow R, not the noise seed.
        assert_eq!(a.mismatch_seed(), 5);
        assert_eq!(b.mismatch_seed(), 5);
        assert_eq!(d.mismatch_seed(), 1);
        randomize(&mut d, 5, 2.5, 2.5);
        assert_eq!(d.mismatch_seed(), 5);
    }

    #[test]
    fn every_draw_is_in_its_range_and_the_block_reproduces_it() {
        for r in 0..50 {
            let mut p = params(1);
            let text = randomize(&mut p, r, 2.5, 2.5);
            for w in &p.wheels {
                assert!((GAIN.0..=GAIN.1).contains(&w.gain));
                assert!((DEADBAND.0..=DEADBAND.1).contains(&w.deadband));
                assert!(w.breakaway >= w.deadband && w.breakaway <= w.deadband + 20.0);
            }
            // One focal length: fx anywhere in its range, fy within the aspect's of it.
            let [fx, fy, ..] = p.camera_truth.intrinsics_error;
            let ((lo, hi), (alo, ahi)) = (INTRINSICS_ERROR[0], INTRINSICS_ERROR[1]);
            assert!((lo..=hi).contains(&fx), "fx {fx}");
            assert!(
                fy - fx >= alo - 1e-6 && fy - fx <= ahi + 1e-6,
                "fx {fx} fy {fy}"
            );
            let rug = p.rug.unwrap();
            assert!(rug.min[0] >= 0.0 && rug.max[0] <= 2.5 + 1e-9);
            assert!(rug.min[1] >= 0.0 && rug.max[1] <= 2.5 + 1e-9);
            // The block, parsed as a config, is the drawn truth.
            let raw: toml::Table = toml::from_str(&text).unwrap();
            let sim: RawSim = raw["sim"].clone().try_into().unwrap();
            let mut q = sim.validate().unwrap();
            q.mismatch_seed = Some(r);
            assert_eq!(q, p, "R = {r}:\n{text}");
        }
    }
}
