//! Looking for a tag: a robot too unsure of its position for the room the wall guard
//! needs stops, turns in place to a heading where the map says a tag is in view, holds
//! there until the fixes have made the room fit (or its time is up), turns back and
//! drives on.

use crate::geometry::wrap_angle;
use crate::msg::{PoseEstimate, Twist};
use crate::time::Time;
use nalgebra::Vector2;

/// A look's turn is done within this of its heading, rad (3 deg: the view was chosen
/// with the tag well inside the image).
const TURN_TOLERANCE: f64 = 0.05;

/// Longest turn of a look, s: a base that does not turn as asked holds where it is.
const MAX_TURN_TIME: f64 = 6.0;

/// A look holds at least this long before it can end, s: the frames taken once turned
/// reach the estimate after the camera's delay.
const MIN_HOLD: f64 = 0.3;

/// When to look and how.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LookParams {
    /// Look once the guard lacks more than this much room, m.
    pub short: f64,
    /// Longest hold at the looking heading, s (0: never look).
    pub hold: f64,
    /// Drive at least this far between two looks, m.
    pub every: f64,
    /// Turn rate of the look, rad/s.
    pub yaw_rate: f64,
    /// Heading loop gain of the turn, rad/s per rad.
    pub kp: f64,
}

/// One step of a look.
#[derive(Debug, Clone, PartialEq)]
pub enum LookStep {
    /// Still looking: command this twist (a turn in place, or zero).
    Drive(Twist),
    /// The look is over (its event text): the follower drives on.
    Done(String),
}

/// The look under way.
#[derive(Debug, Clone, PartialEq)]
struct Look {
    /// When it began.
    began: Time,
    /// The heading it turns to, rad.
    yaw: f64,
    /// The heading it began at and turns back to, rad.
    from: f64,
    /// The position sigma it began with, m.
    sigma: f64,
    /// Holding at the heading since (`None` while turning).
    holding: Option<Time>,
    /// Once the hold is over: since when it turns back, and the event to report.
    back: Option<(Time, String)>,
}

/// Decides when to look and drives the look.
#[derive(Debug, Clone)]
pub struct Looker {
    /// When and how.
    params: LookParams,
    /// The look under way.
    look: Option<Look>,
    /// Distance driven since the last look ended (or was not possible), m.
    driven: f64,
    /// Where the estimate was at the last step, for `driven`.
    last: Option<Vector2<f64>>,
}

impl Looker {
    /// A looker with `params`; the first look may come at once.
    pub fn new(params: LookParams) -> Self {
        Self {
            params,
            look: None,
            driven: f64::INFINITY,
            last: None,
        }
    }

    /// True while a look is under way.
    pub fn active(&self) -> bool {
        self.look.is_some()
    }

    /// Whether to look now, at `p`, with the guard `short` of room: it lacks more than
    /// the threshold and the robot has driven far enough since the last look. Also
    /// counts the distance driven: call it at every step the robot follows its path.
    pub fn due(&mut self, p: Vector2<f64>, short: f64) -> bool {
        let due = self.may_look(p) && short > self.params.short;
        self.driven = self.driven_at(p);
        self.last = Some(p);
        due
    }

    /// Whether a look could be due at `p` with some lack of room: none under way, the
    /// robot far enough from the last. What the guard lacks need not be worked out
    /// where this is false.
    pub fn may_look(&self, p: Vector2<f64>) -> bool {
        self.params.hold > 0.0 && self.look.is_none() && self.driven_at(p) >= self.params.every
    }

    /// The distance driven since the last look once at `p`.
    fn driven_at(&self, p: Vector2<f64>) -> f64 {
        match self.last.map(|q| (p - q).norm()) {
            Some(d) if d.is_finite() => self.driven + d,
            _ => self.driven,
        }
    }

    /// No tag to look at from here: try again once `every` further on.
    pub fn skip(&mut self) {
        self.driven = 0.0;
    }

    /// Begin a look at `t` turning from `from` to `yaw`, from an estimate whose
    /// position sigma is `sigma`.
    pub fn begin(&mut self, t: Time, from: f64, yaw: f64, sigma: f64) {
        self.look = Some(Look {
            began: t,
            yaw,
            from,
            sigma,
            holding: None,
            back: None,
        });
    }

    /// The look's step at `t` with the estimate and what the guard lacks there now.
    /// Turns to the heading, holds still until the room fits (`short` is zero) or the
    /// hold time is up, then turns back to where it began, in place: the follower
    /// would turn back while translating, a motion the calibration knows less well.
    /// Returns `Drive(zero)` when no look is under way.
    pub fn step(&mut self, t: Time, est: &PoseEstimate, short: f64) -> LookStep {
        let params = self.params;
        let Some(look) = self.look.as_mut() else {
            return LookStep::Drive(Twist::default());
        };
        let yaw = est.pose.yaw;
        if look.back.is_none() {
            let holding = match look.holding {
                Some(h) => h,
                None => {
                    if let Some(tw) = turn(&params, t, look.began, yaw, look.yaw) {
                        return LookStep::Drive(tw);
                    }
                    *look.holding.insert(t)
                }
            };
            let fits = short <= 0.0 && t - holding >= MIN_HOLD;
            if !fits && t - holding < params.hold {
                return LookStep::Drive(Twist::default());
            }
            let text = format!(
                "{LOOK_EVENT} done in {:.1} s: position sigma {:.1} cm -> {:.1} cm{}",
                t - look.began,
                look.sigma * 100.0,
                est.position_sigma() * 100.0,
                if fits {
                    ""
                } else {
                    ", still short of room (hold time up)"
                }
            );
            look.back = Some((t, text));
        }
        let since = look.back.as_ref().map_or(t, |(since, _)| *since);
        if let Some(tw) = turn(&params, t, since, yaw, look.from) {
            return LookStep::Drive(tw);
        }
        self.driven = 0.0;
        let text = self.look.take().and_then(|l| l.back).map(|(_, text)| text);
        LookStep::Done(text.unwrap_or_default())
    }
}

/// A turn in place towards `to` (proportional, at most the look's rate), or `None`
/// once within [`TURN_TOLERANCE`] of it, after `since` + [`MAX_TURN_TIME`] (a base that
/// does not turn as asked), or without a finite heading.
fn turn(params: &LookParams, t: Time, since: Time, yaw: f64, to: f64) -> Option<Twist> {
    let err = wrap_angle(to - yaw);
    (err.abs() > TURN_TOLERANCE && t - since < MAX_TURN_TIME && yaw.is_finite()).then(|| {
        let wz = (params.kp * err).clamp(-params.yaw_rate, params.yaw_rate);
        Twist::new(0.0, 0.0, wz)
    })
}

/// Event text of a look (its start and its end).
pub const LOOK_EVENT: &str = "look";

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose2;
    use nalgebra::Matrix3;

    fn params() -> LookParams {
        LookParams {
            short: 0.01,
            hold: 3.0,
            every: 0.5,
            yaw_rate: 1.0,
            kp: 2.0,
        }
    }

    fn est(x: f64, yaw: f64, sigma: f64) -> PoseEstimate {
        PoseEstimate {
            pose: Pose2::new(x, 0.0, yaw),
            cov: Matrix3::from_diagonal(&nalgebra::Vector3::new(
                sigma * sigma,
                sigma * sigma,
                1e-4,
            )),
        }
    }

    #[test]
    fn due_only_when_short_and_far_enough_from_the_last_look() {
        let mut l = Looker::new(params());
        let p = |x: f64| Vector2::new(x, 0.0);
        assert!(!l.due(p(0.0), 0.005));
        assert!(l.due(p(0.0), 0.02));
        l.skip();
        // 0.4 m on: not yet; 0.6 m on: again.
        assert!(!l.due(p(0.4), 0.02));
        assert!(l.due(p(0.6), 0.02));
        // A hold of 0 never looks.
        let mut off = Looker::new(LookParams {
            hold: 0.0,
            ..params()
        });
        assert!(!off.due(p(0.0), 1.0));
        assert!(!off.may_look(p(0.0)));
        // Whether one could be due, without counting the distance: as `due` says.
        let mut l = Looker::new(params());
        assert!(l.may_look(p(0.0)));
        assert!(!l.due(p(0.0), 0.005));
        l.skip();
        assert!(!l.may_look(p(0.4)));
        assert!(!l.due(p(0.4), 0.02));
        assert!(l.may_look(p(0.6)) && l.may_look(p(0.6)));
        assert!(l.due(p(0.6), 0.02));
        l.begin(0.0, 0.0, 1.0, 0.04);
        assert!(!l.may_look(p(2.0)));
    }

    #[test]
    fn a_look_turns_to_its_heading_holds_until_the_room_fits_turns_back_and_ends() {
        let mut l = Looker::new(params());
        l.begin(0.0, 0.0, 1.0, 0.04);
        assert!(l.active());
        // Turning: proportional, capped at the look's rate, no translation.
        let LookStep::Drive(tw) = l.step(0.0, &est(0.0, 0.0, 0.04), 0.03) else {
            panic!("still looking");
        };
        assert_eq!((tw.vx, tw.vy, tw.wz), (0.0, 0.0, 1.0));
        let LookStep::Drive(tw) = l.step(0.1, &est(0.0, 0.8, 0.04), 0.03) else {
            panic!("still looking");
        };
        assert!((tw.wz - 0.4).abs() < 1e-9, "{tw:?}");
        // At the heading: still while short of room, however long under the hold.
        for k in 0..10 {
            let t = 1.0 + 0.2 * f64::from(k);
            assert_eq!(
                l.step(t, &est(0.0, 1.0, 0.03), 0.02),
                LookStep::Drive(Twist::default())
            );
        }
        // The fix made the room: it turns back in place to where it began...
        let LookStep::Drive(tw) = l.step(3.1, &est(0.0, 1.0, 0.009), 0.0) else {
            panic!("turning back");
        };
        assert_eq!((tw.vx, tw.vy, tw.wz), (0.0, 0.0, -1.0));
        let LookStep::Drive(tw) = l.step(3.2, &est(0.0, 0.3, 0.012), 0.0) else {
            panic!("turning back");
        };
        assert!((tw.wz + 0.6).abs() < 1e-9, "{tw:?}");
        // ... and is done, with the sigmas of the end of the hold in the event.
        let LookStep::Done(text) = l.step(3.3, &est(0.0, 0.02, 0.012), 0.0) else {
            panic!("done");
        };
        assert!(text.contains("4.0 cm -> 0.9 cm"), "{text}");
        assert!(!l.active());
        // Just after: not due again until it has driven `every`.
        assert!(!l.due(Vector2::new(0.0, 0.0), 0.05));
    }

    #[test]
    fn a_look_that_gets_no_fix_ends_when_its_hold_is_up() {
        let mut l = Looker::new(params());
        l.begin(0.0, 0.0, 0.0, 0.04);
        // Already at the heading: holds from the first step.
        assert_eq!(
            l.step(0.0, &est(0.0, 0.0, 0.04), 0.03),
            LookStep::Drive(Twist::default())
        );
        assert_eq!(
            l.step(2.9, &est(0.0, 0.0, 0.04), 0.03),
            LookStep::Drive(Twist::default())
        );
        let LookStep::Done(text) = l.step(3.0, &est(0.0, 0.0, 0.045), 0.03) else {
            panic!("done");
        };
        assert!(text.contains("hold time up"), "{text}");
        assert!(!l.active());
        // A base that does not turn gives its turn up after MAX_TURN_TIME and holds.
        let mut l = Looker::new(params());
        l.begin(0.0, 0.0, 2.0, 0.04);
        assert!(
            matches!(l.step(5.9, &est(0.0, 0.0, 0.04), 0.03), LookStep::Drive(t) if t.wz > 0.0)
        );
        assert_eq!(
            l.step(6.0, &est(0.0, 0.0, 0.04), 0.03),
            LookStep::Drive(Twist::default())
        );
    }
}
