//! Fits of the ladder: gain and deadband per axis with the residual, every wheel's curve (each way, the bend shared) jointly with the rollers' efficiencies, and the screen that drops misread steps.

use super::ladder::MOVING_WHEEL_SPEED;
use super::*;
use crate::drive::{
    AxisCalib, DriveParams, Mecanum, WheelCalib, WheelCurve, WheelLine, WheelsCalib, MAX_CURVATURE,
};
use nalgebra::{DMatrix, DVector};

/// Rounds of the alternating per-wheel fit (wheel curves given the efficiencies, then
/// efficiencies given the curves); it converges to 1e-6 in a handful.
const WHEEL_FIT_ROUNDS: usize = 30;
/// The alternating fit stops when no efficiency moved more than this.
const WHEEL_FIT_TOLERANCE: f64 = 1e-9;
/// ... and no deadband more than this, PWM (the curve's linearisation point).
const DEADBAND_TOLERANCE: f64 = 1e-6;
/// A component's weight is capped at that of a misfit this fraction of the overall one,
/// so one nearly exact component cannot take the whole fit.
const MIN_WEIGHT_SIGMA_FRACTION: f64 = 0.05;
/// The combination of the eight lines (FL, FR, BL, BR forward, then backward) no
/// ladder pattern sees: the front wheels faster forward and slower backward, the back
/// wheels the opposite (the mecanum's fourth Hadamard vector, which moves no body).
const UNSEEN_LINES: [f64; 8] = [1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 1.0, 1.0];
/// Weight of the prior row on [`UNSEEN_LINES`], against the data's mean column norm:
/// the data cannot see that combination, except through what the model leaves out
/// (stiction on the low steps), which must not set it.
const KERNEL_PRIOR_WEIGHT: f64 = 1.0;
/// A step is used by the per-wheel fit only if its PWM exceeds every wheel's fitted
/// deadband by this much: below it a wheel stands still and the line does not hold.
const ABOVE_DEADBAND: f64 = 2.0;

/// Joint least-squares fit of each wheel's curve `w_i = gain_i × x (1 − q x / span_i)`,
/// `x = |pwm| − deadband_i` ([`crate::drive::WheelCurve`]), one for each way the wheel
/// turns, the curvature `q` shared by the four, and the strafe and yaw efficiencies,
/// from every ladder step of the three axes.
///
/// A step with pattern `P` (the axis' signs) and PWM `p` turns wheel `i` at
/// `P_i sgn(p) w_i(|p|)`; the body moves at `E J⁺ ω` with `J⁺` the mecanum forward
/// kinematics and `E = diag(1, strafe, rotate)`. The forward, strafe and rotate
/// patterns multiplied into the rows of `J⁺` give all four Hadamard vectors, so the
/// four wheels are separable (the single pattern of one axis sees only three combinations
/// of them). Rows are in body speed at the wheel (m/s; the yaw row times the lever).
///
/// Each row is weighted by the misfit of its axis and component in the plainest fit
/// (one line per wheel): a short turn in place measures its yaw well and its drift
/// poorly (a tag's orientation noise swings the position round it), a straight step
/// the other way round. With those weights held, each added shape is kept only when
/// the steps ask for it (an F test): the backward lines apart from the forward ones,
/// and the curvature (straight lines otherwise).
pub fn fit_wheels(kin: &Mecanum, fits: &[AxisFit]) -> Result<WheelsCalib, CalibError> {
    let steps = wheel_steps(kin, fits);
    let plain = fit_wheel_curves(kin, &steps, Split::None, 0.0, None)?;
    let held = plain.held;
    let mut best = fit_curved(kin, &steps, Split::None, &held, plain)?;
    // Each wheel's backward line only when the steps say so (half the steps per line
    // is a noisier line otherwise), in two nested F tests: first its own gain (a
    // gearbox weaker one way: a base that curves when it backs), then its own
    // deadband too. One test of all eight added parameters dilutes the gains, which
    // matter most, among the deadbands, which the steps see poorly.
    for (split, threshold) in [(Split::Gains, GAIN_SPLIT_F), (Split::Full, SPLIT_F)] {
        let Ok(line) = fit_wheel_curves(kin, &steps, split, 0.0, Some(&held)) else {
            continue;
        };
        let fit = fit_curved(kin, &steps, split, &held, line)?;
        let added = split.params() - best.split.params();
        let params = split.params() + usize::from(fit.wheels.curvature > 0.0);
        let dof = fit.rows.saturating_sub(params).max(1) as f64;
        let f = ((best.rss - fit.rss) / added as f64) / (fit.rss / dof).max(f64::MIN_POSITIVE);
        tracing::debug!(?split, f, threshold, rows = fit.rows, "backward lines: F");
        if f > threshold {
            best = fit;
        }
    }
    Ok(best.wheels)
}

/// How far the backward lines are a wheel's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Split {
    /// One line per wheel, both ways.
    None,
    /// Each way its own gain, one zero-speed crossing (intercept) per wheel.
    Gains,
    /// Each way its own gain and deadband.
    Full,
}

impl Split {
    /// Parameters of the fit: gains, intercepts and the two efficiencies (the prior
    /// row pins one combination of the backward gains, and of the deadbands).
    fn params(self) -> usize {
        match self {
            Split::None => 10,
            Split::Gains => 13,
            Split::Full => 16,
        }
    }

    /// The intercept column (of eight) line `k` (0-3 forward, 4-7 backward) uses.
    fn intercept(self, k: usize) -> usize {
        match self {
            Split::Full => k,
            Split::None | Split::Gains => k % 4,
        }
    }
}

/// An F statistic above this gives each wheel its own backward gain (about the 0.1 %
/// point for 3 and 100 degrees of freedom, widened as [`SPLIT_F`] is).
const GAIN_SPLIT_F: f64 = 4.5;
/// An F statistic above this gives each wheel its own backward deadband too (about
/// the 0.1 % point for 3 and 100 degrees of freedom: the weights, nine misfits
/// estimated from a few dozen steps, make the statistic wider than its F law).
const SPLIT_F: f64 = 6.5;
/// An F statistic above this keeps the curvature (about the 5 % point for 1 and 100
/// degrees of freedom: motors do flatten towards full PWM, so the bar is lower than
/// for the eight backward lines; the weights from the straight fit, which the bend
/// inflates, make it stricter still).
const CURVE_F: f64 = 3.9;
/// Golden-section steps of the curvature search: the bracket shrinks to 1e-6 of
/// [`MAX_CURVATURE`].
const CURVE_SEARCH_STEPS: usize = 30;

/// One ladder step as the per-wheel fit sees it.
#[derive(Debug, Clone, Copy)]
struct WheelStep {
    /// The axis it was driven on (0 forward, 1 strafe, 2 rotate).
    axis: usize,
    /// The axis' pattern times the PWM's sign.
    pat: [f64; 4],
    /// |PWM|.
    pwm: f64,
    /// Measured body twist at the wheel: vx, vy, wz × lever (m/s).
    v: [f64; 3],
}

/// Every step of `fits` that moved.
fn wheel_steps(kin: &Mecanum, fits: &[AxisFit]) -> Vec<WheelStep> {
    fits.iter()
        .flat_map(|f| {
            let axis = f.axis.index();
            let pat = f.axis.pattern().map(f64::from);
            f.samples
                .iter()
                .filter(|s| s.speed.abs() >= MOVING_WHEEL_SPEED && s.twist.is_finite())
                .map(move |s| WheelStep {
                    axis,
                    pat: pat.map(|x| x * s.pwm.signum()),
                    pwm: s.pwm.abs(),
                    v: [s.twist.vx, s.twist.vy, s.twist.wz * kin.lever],
                })
        })
        .collect()
}

/// What the fits compared with each other hold fixed, from the plainest one: the
/// weights, and the PWM a step must exceed (the same steps in each).
#[derive(Debug, Clone, Copy)]
struct Held {
    /// Misfit per axis and component, m/s.
    sigma: [[f64; 3]; 3],
    /// PWM floor.
    floor: f64,
}

/// A per-wheel fit and what the comparisons need.
#[derive(Debug, Clone, Copy)]
struct WheelFit {
    /// The fitted wheels.
    wheels: WheelsCalib,
    /// Weighted squared misfit.
    rss: f64,
    /// Rows (three per step used).
    rows: usize,
    /// Which lines it gave each way.
    split: Split,
    /// The weights and floor it used (held or estimated).
    held: Held,
}

/// `line` (straight curves), or the fit at the curvature that fits best (a
/// golden-section search over [0, [`MAX_CURVATURE`]]) when it explains significantly
/// more.
fn fit_curved(
    kin: &Mecanum,
    steps: &[WheelStep],
    split: Split,
    held: &Held,
    line: WheelFit,
) -> Result<WheelFit, CalibError> {
    let rss = |q: f64| {
        fit_wheel_curves(kin, steps, split, q, Some(held)).map_or(f64::INFINITY, |f| f.rss)
    };
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut lo, mut hi) = (0.0, MAX_CURVATURE);
    let (mut a, mut b) = (hi - g * (hi - lo), lo + g * (hi - lo));
    let (mut fa, mut fb) = (rss(a), rss(b));
    for _ in 0..CURVE_SEARCH_STEPS {
        if fa <= fb {
            (hi, b, fb) = (b, a, fa);
            a = hi - g * (hi - lo);
            fa = rss(a);
        } else {
            (lo, a, fa) = (a, b, fb);
            b = lo + g * (hi - lo);
            fb = rss(b);
        }
    }
    let q = 0.5 * (lo + hi);
    let Ok(curved) = fit_wheel_curves(kin, steps, split, q, Some(held)) else {
        return Ok(line);
    };
    let dof = curved.rows.saturating_sub(split.params() + 1).max(1) as f64;
    let f = (line.rss - curved.rss) / (curved.rss / dof).max(f64::MIN_POSITIVE);
    tracing::debug!(f, q, ?split, threshold = CURVE_F, "curvature: F");
    Ok(if f > CURVE_F { curved } else { line })
}

/// One curve per wheel (`split` false) or one per wheel and direction, at curvature
/// `q`, by alternating least squares. `held`: each axis and component's misfit to
/// weight its rows by and the PWM floor; `None` estimates both from the fit itself
/// (feasible weighted least squares; the floor clears every fitted deadband). The
/// curve's bend is linearised about the previous round's deadband, so each round
/// stays a linear problem.
fn fit_wheel_curves(
    kin: &Mecanum,
    steps: &[WheelStep],
    split: Split,
    q: f64,
    held: Option<&Held>,
) -> Result<WheelFit, CalibError> {
    // Rows of J⁺ per unit wheel speed, in m/s at the wheel.
    let jp = {
        let q = kin.wheel_radius / 4.0;
        [[q, q, q, q], [-q, q, q, -q], [-q, q, -q, q]]
    };
    let mut eff = [1.0; 3];
    let mut sigma = held.map_or([[1.0; 3]; 3], |h| h.sigma);
    // (gain, deadband) of wheel i turning forward (line i) and backward (line 4 + i):
    // a motor and gearbox are rarely as strong one way as the other.
    let mut lines = [(0.0, 0.0); 8];
    // The line a step drives wheel i on: its direction is the pattern's sign.
    let line = |pat: &[f64; 4], i: usize| {
        if split != Split::None && pat[i] < 0.0 {
            4 + i
        } else {
            i
        }
    };
    let icol = |k: usize| split.intercept(k);
    let mut floor = held.map_or(0.0, |h| h.floor); // PWM a step must exceed to be used
    let bad = |gain: f64, deadband: f64| CalibError::BadFit {
        axis: "wheels",
        gain,
        deadband,
    };
    let mut residual = 0.0;
    let (mut rss, mut rows) = (0.0, 0);
    // Intercepts whose lines crossed zero speed below zero PWM: pinned through the
    // origin.
    let mut pinned = [false; 8];
    for _ in 0..WHEEL_FIT_ROUNDS {
        let used: Vec<&WheelStep> = steps.iter().filter(|s| s.pwm > floor).collect();
        if used.len() < 2 * MIN_MOVING_STEPS {
            return Err(CalibError::TooFewMoving {
                axis: "wheels",
                moving: used.len(),
                total: steps.len(),
            });
        }
        // Curves given the efficiencies: unknowns (a_k, b_k), w = a_k z_k(|p|) + b_k
        // with z = |p| − q x̂² / span at the last deadband (z = |p| for a line).
        let z = |k: usize, p: f64| {
            let last = WheelCurve {
                gain: lines[k].0,
                deadband: lines[k].1,
                curvature: q,
            };
            let x = (p - last.deadband).max(0.0);
            p - q * x * x / last.span()
        };
        let n = used.len() * 3;
        let mut a = DMatrix::<f64>::zeros(n + 2, 16);
        let mut y = DVector::<f64>::zeros(n + 2);
        for (k, st) in used.iter().enumerate() {
            for c in 0..3 {
                let r = 3 * k + c;
                let wt = 1.0 / sigma[st.axis][c];
                y[r] = wt * st.v[c];
                for (i, jpi) in jp[c].iter().enumerate() {
                    let k = line(&st.pat, i);
                    let m = wt * eff[c] * jpi * st.pat[i];
                    a[(r, k)] = m * z(k, st.pwm);
                    // A zero column: the minimum-norm solution leaves its term at 0.
                    a[(r, 8 + icol(k))] = if pinned[icol(k)] { 0.0 } else { m };
                }
            }
        }
        // The three patterns cannot tell front wheels stronger forward and back wheels
        // stronger backward from the opposite (one combination of the eight lines is
        // unseen, for the gains and for the deadbands): a prior row on exactly that
        // combination settles it at "as strong both ways", and nothing else.
        let priors: &[(usize, usize)] = match split {
            Split::None => &[],
            Split::Gains => &[(n, 0)],
            Split::Full => &[(n, 0), (n + 1, 8)],
        };
        for &(row, offset) in priors {
            let scale = KERNEL_PRIOR_WEIGHT
                * (0..8).map(|l| a.column(offset + l).norm()).sum::<f64>()
                / 8.0;
            for (l, k) in UNSEEN_LINES.iter().enumerate() {
                a[(row, offset + l)] = scale * k;
            }
        }
        let theta = a
            .clone()
            .svd(true, true)
            .solve(&y, 1e-12)
            .map_err(|_| bad(f64::NAN, f64::NAN))?;
        let mut repin = false;
        let mut deadband_moved: f64 = 0.0;
        for k in (0..8).filter(|&k| split != Split::None || k < 4) {
            let gain = theta[k];
            let deadband = if pinned[icol(k)] {
                0.0
            } else {
                -theta[8 + icol(k)] / gain
            };
            if !(gain.is_finite() && gain > 0.0 && deadband.is_finite()) {
                return Err(bad(gain, deadband));
            }
            if deadband < 0.0 {
                pinned[icol(k)] = true;
                repin = true;
            }
            deadband_moved = deadband_moved.max((deadband.max(0.0) - lines[k].1).abs());
            lines[k] = (gain, deadband.max(0.0));
        }
        if repin {
            continue;
        }
        let curve = |k: usize, p: f64| {
            WheelCurve {
                gain: lines[k].0,
                deadband: lines[k].1,
                curvature: q,
            }
            .speed(p)
        };
        // The kinematic body speed of a step's wheels on component c.
        let kinematic = |st: &WheelStep, c: usize| -> f64 {
            (0..4)
                .map(|i| jp[c][i] * st.pat[i] * curve(line(&st.pat, i), st.pwm))
                .sum()
        };
        // Efficiencies given the curves: per axis, measured = e × kinematic.
        let mut moved: f64 = 0.0;
        for c in 1..3 {
            let (mut num, mut den) = (0.0, 0.0);
            for st in &used {
                let u = kinematic(st, c);
                let w = sigma[st.axis][c].powi(-2);
                num += w * st.v[c] * u;
                den += w * u * u;
            }
            if den <= 0.0 {
                return Err(bad(f64::NAN, f64::NAN));
            }
            moved = moved.max((num / den - eff[c]).abs());
            eff[c] = num / den;
        }
        // Misfits: unweighted (the residual), per axis and component (the weights) and
        // weighted (the comparisons).
        let mut sq_g = [[0.0; 3]; 3];
        let mut count = [0usize; 3];
        let (mut sq, mut wsq) = (0.0, 0.0);
        for st in &used {
            count[st.axis] += 1;
            for c in 0..3 {
                let e2 = (st.v[c] - eff[c] * kinematic(st, c)).powi(2);
                sq_g[st.axis][c] += e2;
                sq += e2;
                wsq += e2 / sigma[st.axis][c].powi(2);
            }
        }
        residual = (sq / n as f64).sqrt() / kin.wheel_radius;
        (rss, rows) = (wsq, n);
        if held.is_none() {
            let rms = (sq / n as f64).sqrt();
            for (g, sg) in sigma.iter_mut().enumerate() {
                for c in 0..3 {
                    sg[c] = (sq_g[g][c] / count[g].max(1) as f64)
                        .sqrt()
                        .max(MIN_WEIGHT_SIGMA_FRACTION * rms)
                        .max(f64::MIN_POSITIVE);
                }
            }
        }
        let mut floor_moved = false;
        if held.is_none() {
            let new_floor = lines.iter().map(|l| l.1).fold(0.0, f64::max) + ABOVE_DEADBAND;
            floor_moved = (new_floor - floor).abs() > 0.5;
            floor = floor.max(new_floor);
        }
        if moved < WHEEL_FIT_TOLERANCE && !floor_moved && deadband_moved < DEADBAND_TOLERANCE {
            break;
        }
    }
    if split == Split::None {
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
        reverse: (split != Split::None).then_some(WheelLine {
            gain: lines[4 + i].0,
            deadband: lines[4 + i].1,
        }),
    };
    Ok(WheelFit {
        wheels: WheelsCalib {
            fl: wheel(0),
            fr: wheel(1),
            bl: wheel(2),
            br: wheel(3),
            strafe: eff[1],
            rotate: eff[2],
            residual,
            curvature: q,
        },
        rss,
        rows,
        split,
        held: Held { sigma, floor },
    })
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
        let used: Vec<usize> = (0..kept.len()).filter(|&i| moving(&&kept[i])).collect();
        if used.len() <= MIN_MOVING_STEPS + 1 {
            break;
        }
        // Each step against the line of the others, its own PWM level left out: a
        // misread pair (a tag switch seen going there and again coming back) cannot
        // pull the line it is judged by.
        let mut worst: Option<(usize, f64, f64)> = None; // (index, misfit, score)
        for &i in &used {
            let level = kept[i].pwm.abs();
            let rest: Vec<Sample> = kept
                .iter()
                .filter(|s| s.pwm.abs() != level)
                .copied()
                .collect();
            let Ok(line) = fit_axis(axis, &rest) else {
                continue;
            };
            let model = |s: &Sample| line.gain * (s.pwm.abs() - line.deadband).max(0.0);
            let mut r: Vec<f64> = rest
                .iter()
                .filter(moving)
                .map(|s| (s.speed.abs() - model(s)).abs())
                .collect();
            if r.is_empty() {
                continue;
            }
            r.sort_by(f64::total_cmp);
            let sigma = (1.4826 * r[r.len() / 2]).max(MIN_OUTLIER_SIGMA);
            let off = (kept[i].speed.abs() - model(&kept[i])).abs();
            // Off by many sigmas and by a good part of the speed: a misread, not the
            // curve bending away from a line (the fastest step of a saturating motor).
            let gross = off > GROSS_FRACTION * model(&kept[i]).max(MIN_OUTLIER_SIGMA);
            let score = if gross { off / sigma } else { 0.0 };
            if worst.is_none_or(|w| score > w.2) {
                worst = Some((i, off, score));
            }
        }
        let Some((worst, off, score)) = worst else {
            break;
        };
        if score <= OUTLIER_MADS {
            break;
        }
        tracing::warn!(
            "{}: PWM {} moved {:.3} wheel rad/s, {:.2} off the line of the other steps: dropped as an outlier",
            axis.name(),
            kept[worst].pwm,
            kept[worst].speed,
            off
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
/// An outlier is also off by at least this fraction of the speed its line predicts.
const GROSS_FRACTION: f64 = 0.2;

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
