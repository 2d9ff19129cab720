//! Fits of the ladder: gain and deadband per axis with the residual, and every wheel jointly with the rollers' efficiencies.

use super::ladder::MOVING_WHEEL_SPEED;
use super::*;
use crate::drive::{AxisCalib, DriveParams, Mecanum, WheelCalib, WheelLine, WheelsCalib};
use nalgebra::{DMatrix, DVector};

/// Rounds of the alternating per-wheel fit (wheel lines given the efficiencies, then
/// efficiencies given the lines); it converges to 1e-6 in a handful.
const WHEEL_FIT_ROUNDS: usize = 30;
/// The alternating fit stops when no efficiency moved more than this.
const WHEEL_FIT_TOLERANCE: f64 = 1e-9;
/// A component's weight is capped at that of a misfit this fraction of the overall one,
/// so one nearly exact component cannot take the whole fit.
const MIN_WEIGHT_SIGMA_FRACTION: f64 = 0.05;
/// Weight of the prior that a wheel is as strong backward as forward, against the
/// data's own column norms: enough to fix the one combination the ladder cannot see,
/// too little to move the others.
const PRIOR_WEIGHT: f64 = 1e-3;
/// A step is used by the per-wheel fit only if its PWM exceeds every wheel's fitted
/// deadband by this much: below it a wheel stands still and the line does not hold.
const ABOVE_DEADBAND: f64 = 2.0;

/// Joint least-squares fit of each wheel's lines `w_i = gain_i × (|pwm| - deadband_i)`,
/// one for each way the wheel turns, and the strafe and yaw efficiencies from every ladder step of the three axes.
///
/// A step with pattern `P` (the axis' signs) and PWM `p` turns wheel `i` at
/// `P_i sgn(p) w_i(|p|)`; the body moves at `E J⁺ ω` with `J⁺` the mecanum forward
/// kinematics and `E = diag(1, strafe, rotate)`. The forward, strafe and rotate
/// patterns multiplied into the rows of `J⁺` give all four Hadamard vectors, so the
/// four wheels are separable (the single pattern of one axis sees only three combinations
/// of them). Rows are in body speed at the wheel (m/s; the yaw row times the lever).
pub fn fit_wheels(kin: &Mecanum, fits: &[AxisFit]) -> Result<WheelsCalib, CalibError> {
    let (same, rss_same, n) = fit_wheel_lines(kin, fits, false)?;
    let Ok((split, rss_split, _)) = fit_wheel_lines(kin, fits, true) else {
        return Ok(same);
    };
    // Each wheel's second line only when the steps say so: an F test of the eight
    // parameters it adds (half the steps per line is a noisier line otherwise).
    let dof = n.saturating_sub(18).max(1) as f64;
    let f = ((rss_same - rss_split) / 8.0) / (rss_split / dof).max(f64::MIN_POSITIVE);
    Ok(if f > SPLIT_F { split } else { same })
}

/// An F statistic above this keeps a wheel's backward line apart from its forward one
/// (about the 1 % point for 8 and 100 degrees of freedom).
const SPLIT_F: f64 = 2.7;

/// [`fit_wheels`] with one line per wheel (`split` false) or one per wheel and direction;
/// with the weighted squared misfit and the number of rows.
fn fit_wheel_lines(
    kin: &Mecanum,
    fits: &[AxisFit],
    split: bool,
) -> Result<(WheelsCalib, f64, usize), CalibError> {
    let lever = kin.lever;
    // (pattern × sign, |pwm|, measured twist) of every step that moved.
    let steps: Vec<([f64; 4], f64, [f64; 3])> = fits
        .iter()
        .flat_map(|f| {
            let pat = f.axis.pattern().map(f64::from);
            f.samples
                .iter()
                .filter(|s| s.speed.abs() >= MOVING_WHEEL_SPEED && s.twist.is_finite())
                .map(move |s| {
                    let sg = s.pwm.signum();
                    (
                        pat.map(|x| x * sg),
                        s.pwm.abs(),
                        [s.twist.vx, s.twist.vy, s.twist.wz * lever],
                    )
                })
        })
        .collect();
    // Rows of J⁺ per unit wheel speed, in m/s at the wheel.
    let jp = {
        let q = kin.wheel_radius / 4.0;
        [[q, q, q, q], [-q, q, q, -q], [-q, q, -q, q]]
    };
    let mut eff = [1.0; 3];
    let mut sigma = [1.0; 3]; // misfit per component (x, y, yaw × lever), for the weights
                              // (gain, deadband) of wheel i turning forward (line i) and backward (line 4 + i):
                              // a motor and gearbox are rarely as strong one way as the other.
    let mut lines = [(0.0, 0.0); 8];
    // The line a step drives wheel i on: its direction is the pattern's sign.
    let line = |pat: &[f64; 4], i: usize| if split && pat[i] < 0.0 { 4 + i } else { i };
    let mut floor = 0.0; // PWM a step must exceed to be used
    let bad = |gain: f64, deadband: f64| CalibError::BadFit {
        axis: "wheels",
        gain,
        deadband,
    };
    let mut residual = 0.0;
    // The unweighted squared misfit and the rows it is over, for the F test.
    let (mut rss, mut rows) = (0.0, 0);
    // Lines that crossed zero speed below zero PWM: pinned through the origin.
    let mut pinned = [false; 8];
    for _ in 0..WHEEL_FIT_ROUNDS {
        let used: Vec<_> = steps.iter().filter(|s| s.1 > floor).collect();
        if used.len() < 2 * MIN_MOVING_STEPS {
            return Err(CalibError::TooFewMoving {
                axis: "wheels",
                moving: used.len(),
                total: steps.len(),
            });
        }
        // Lines given the efficiencies: unknowns (a_k, b_k), w = a_k |p| + b_k.
        let n = used.len() * 3;
        let mut a = DMatrix::<f64>::zeros(n + 8, 16);
        let mut y = DVector::<f64>::zeros(n + 8);
        for (k, (pat, p, v)) in used.iter().enumerate() {
            for c in 0..3 {
                let r = 3 * k + c;
                let wt = 1.0 / sigma[c];
                y[r] = wt * v[c];
                for i in 0..4 {
                    let k = line(pat, i);
                    let m = wt * eff[c] * jp[c][i] * pat[i];
                    a[(r, k)] = m * p;
                    // A zero column: the minimum-norm solution leaves its term at 0.
                    a[(r, 8 + k)] = if pinned[k] { 0.0 } else { m };
                }
            }
        }
        // The three patterns cannot tell front wheels stronger forward and back wheels
        // stronger backward from the opposite (one combination per PWM is unseen): a
        // weak prior, each wheel as strong both ways, settles that combination alone.
        for i in (0..4).filter(|_| split) {
            for (row, col) in [(n + i, i), (n + 4 + i, 8 + i)] {
                let scale = PRIOR_WEIGHT * a.column(col).norm().max(a.column(col + 4).norm());
                a[(row, col)] = scale;
                a[(row, col + 4)] = -scale;
            }
        }
        let theta = a
            .clone()
            .svd(true, true)
            .solve(&y, 1e-12)
            .map_err(|_| bad(f64::NAN, f64::NAN))?;
        let mut repin = false;
        for k in (0..8).filter(|&k| split || k < 4) {
            let gain = theta[k];
            let deadband = if pinned[k] { 0.0 } else { -theta[8 + k] / gain };
            if !(gain.is_finite() && gain > 0.0 && deadband.is_finite()) {
                return Err(bad(gain, deadband));
            }
            if deadband < 0.0 {
                pinned[k] = true;
                repin = true;
            }
            lines[k] = (gain, deadband.max(0.0));
        }
        if repin {
            continue;
        }
        // Efficiencies given the lines: per axis, measured = e × kinematic.
        let mut moved: f64 = 0.0;
        for c in 1..3 {
            let (mut num, mut den) = (0.0, 0.0);
            for (pat, p, v) in &used {
                let u: f64 = (0..4)
                    .map(|i| {
                        let (g, d) = lines[line(pat, i)];
                        jp[c][i] * pat[i] * g * (p - d)
                    })
                    .sum();
                num += v[c] * u;
                den += u * u;
            }
            if den <= 0.0 {
                return Err(bad(f64::NAN, f64::NAN));
            }
            moved = moved.max((num / den - eff[c]).abs());
            eff[c] = num / den;
        }
        let mut sq_c = [0.0; 3];
        for (pat, p, v) in &used {
            for c in 0..3 {
                let u: f64 = (0..4)
                    .map(|i| {
                        let (g, d) = lines[line(pat, i)];
                        jp[c][i] * pat[i] * g * (p - d)
                    })
                    .sum();
                sq_c[c] += (v[c] - eff[c] * u).powi(2);
            }
        }
        let sq: f64 = sq_c.iter().sum();
        residual = (sq / n as f64).sqrt() / kin.wheel_radius;
        (rss, rows) = (sq, n);
        // Feasible weighted least squares: each component weighted by its own misfit
        // (the tag gives yaw far more precisely than position, per metre at the wheel).
        let rms = (sq / n as f64).sqrt();
        for c in 0..3 {
            sigma[c] = (sq_c[c] / used.len() as f64)
                .sqrt()
                .max(MIN_WEIGHT_SIGMA_FRACTION * rms)
                .max(f64::MIN_POSITIVE);
        }
        let new_floor = lines.iter().map(|l| l.1).fold(0.0, f64::max) + ABOVE_DEADBAND;
        let floor_moved = (new_floor - floor).abs() > 0.5;
        floor = floor.max(new_floor);
        if moved < WHEEL_FIT_TOLERANCE && !floor_moved {
            break;
        }
    }
    if !split {
        for i in 0..4 {
            lines[4 + i] = lines[i];
        }
    }
    for &(gain, deadband) in &lines {
        if !(0.0..255.0).contains(&deadband) {
            return Err(bad(gain, deadband));
        }
    }
    let wheel = |i: usize| WheelCalib {
        gain: lines[i].0,
        deadband: lines[i].1,
        reverse: split.then_some(WheelLine {
            gain: lines[4 + i].0,
            deadband: lines[4 + i].1,
        }),
    };
    let wheels = WheelsCalib {
        fl: wheel(0),
        fr: wheel(1),
        bl: wheel(2),
        br: wheel(3),
        strafe: eff[1],
        rotate: eff[2],
        residual,
    };
    Ok((wheels, rss, rows))
}

/// The steps of one axis worth fitting: a step that moved the wrong way is an
/// outlier (a tag switch, a misread) while fewer steps did so than went the right
/// way, and the wiring's fault only when as many did; then the steps far off the
/// axis' line (more than [`OUTLIER_MADS`] robust sigmas, at most [`MAX_OUTLIERS`]).
/// Each step dropped is logged.
pub fn screen(axis: Axis, samples: &[Sample]) -> Result<Vec<Sample>, CalibError> {
    let moving = |s: &&Sample| s.speed.abs() >= MOVING_WHEEL_SPEED;
    let wrong = |s: &&Sample| s.speed.signum() != s.pwm.signum();
    let n_wrong = samples.iter().filter(moving).filter(wrong).count();
    let n_right = samples.iter().filter(moving).count() - n_wrong;
    if n_wrong > 0 && n_wrong >= n_right {
        let worst = samples
            .iter()
            .filter(moving)
            .filter(wrong)
            .max_by(|a, b| a.pwm.abs().total_cmp(&b.pwm.abs()));
        if let Some(s) = worst {
            return Err(CalibError::WrongDirection {
                axis: axis.name(),
                pwm: s.pwm,
                speed: s.speed,
            });
        }
    }
    let mut kept: Vec<Sample> = Vec::with_capacity(samples.len());
    for s in samples {
        if moving(&s) && wrong(&s) {
            tracing::warn!(
                "{}: PWM {} moved {:.3} wheel rad/s the wrong way, unlike {n_right} other steps: dropped as an outlier",
                axis.name(),
                s.pwm,
                s.speed
            );
        } else {
            kept.push(*s);
        }
    }
    for _ in 0..MAX_OUTLIERS {
        let Ok(line) = fit_axis(axis, &kept) else {
            break;
        };
        let misfit = |s: &Sample| {
            let model = line.gain * (s.pwm.abs() - line.deadband).max(0.0);
            (s.speed.abs() - model).abs()
        };
        let used: Vec<usize> = (0..kept.len()).filter(|&i| moving(&&kept[i])).collect();
        if used.len() <= MIN_MOVING_STEPS + 1 {
            break;
        }
        let mut r: Vec<f64> = used.iter().map(|&i| misfit(&kept[i])).collect();
        r.sort_by(f64::total_cmp);
        let sigma = (1.4826 * r[r.len() / 2]).max(MIN_OUTLIER_SIGMA);
        let Some(&worst) = used
            .iter()
            .max_by(|&&a, &&b| misfit(&kept[a]).total_cmp(&misfit(&kept[b])))
        else {
            break;
        };
        if misfit(&kept[worst]) <= OUTLIER_MADS * sigma {
            break;
        }
        tracing::warn!(
            "{}: PWM {} moved {:.3} wheel rad/s, {:.2} off the line: dropped as an outlier",
            axis.name(),
            kept[worst].pwm,
            kept[worst].speed,
            misfit(&kept[worst])
        );
        kept.remove(worst);
    }
    Ok(kept)
}

/// A step further off its axis' line than this many robust sigmas is dropped.
const OUTLIER_MADS: f64 = 5.0;
/// At most this many steps per axis are dropped as off the line.
const MAX_OUTLIERS: usize = 2;
/// The robust sigma is at least this, wheel rad/s (the tag noise of a step).
const MIN_OUTLIER_SIGMA: f64 = 0.1;

/// Least-squares fit of `|speed| = gain × (|pwm| - deadband)` over the steps that
/// moved; the residual is the RMS misfit in wheel rad/s. A line that would cross
/// zero speed below zero PWM (a curve that bends, stiction above the deadband) is
/// pinned through the origin: deadband 0.
pub fn fit_axis(axis: Axis, samples: &[Sample]) -> Result<AxisCalib, CalibError> {
    let mut pts = Vec::new();
    for s in samples {
        if s.speed.abs() < MOVING_WHEEL_SPEED {
            continue;
        }
        if s.speed.signum() != s.pwm.signum() {
            return Err(CalibError::WrongDirection {
                axis: axis.name(),
                pwm: s.pwm,
                speed: s.speed,
            });
        }
        pts.push((s.pwm.abs(), s.speed.abs()));
    }
    if pts.len() < MIN_MOVING_STEPS {
        return Err(CalibError::TooFewMoving {
            axis: axis.name(),
            moving: pts.len(),
            total: samples.len(),
        });
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 {
        return Err(CalibError::TooFewMoving {
            axis: axis.name(),
            moving: 1,
            total: samples.len(),
        });
    }
    let mut gain = sxy / sxx;
    let mut intercept = my - gain * mx;
    let mut deadband = -intercept / gain;
    if gain > 0.0 && deadband < 0.0 {
        let (sxx0, sxy0) = pts
            .iter()
            .fold((0.0, 0.0), |(a, b), p| (a + p.0 * p.0, b + p.0 * p.1));
        gain = sxy0 / sxx0;
        intercept = 0.0;
        deadband = 0.0;
    }
    if !(gain.is_finite() && gain > 0.0 && deadband.is_finite() && (0.0..255.0).contains(&deadband))
    {
        return Err(CalibError::BadFit {
            axis: axis.name(),
            gain,
            deadband,
        });
    }
    let residual = (pts
        .iter()
        .map(|p| (p.1 - (gain * p.0 + intercept)).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Ok(AxisCalib {
        gain,
        deadband,
        residual,
    })
}

/// Ladder and fit for every axis.
pub fn identify(
    rig: &mut dyn Rig,
    drive: &DriveParams,
    plan: &CalibPlan,
) -> Result<[AxisFit; 3], CalibError> {
    let kin = Mecanum::new(drive);
    let mut fits = Vec::with_capacity(3);
    for (axis, ap) in Axis::ALL.into_iter().zip(plan.axes.iter()) {
        let samples = screen(axis, &measure_axis(rig, &kin, axis, ap)?)?;
        let calib = fit_axis(axis, &samples)?;
        fits.push(AxisFit {
            axis,
            calib,
            samples,
        });
    }
    let mut it = fits.into_iter();
    match (it.next(), it.next(), it.next()) {
        (Some(a), Some(b), Some(c)) => Ok([a, b, c]),
        _ => Err(CalibError::Invalid {
            key: "axes",
            message: "expected three axes".into(),
        }),
    }
}
