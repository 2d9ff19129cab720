//! The live view: a run-log sink that serves the run as it happens over Foxglove's
//! WebSocket protocol (the `foxglove` SDK's server, in a context of its own), mapping
//! records to Foxglove's well-known schemas: pose, `/tf`, covariance ellipse, scene
//! (walls, obstacles, tags, landmark estimates, simulated truth), camera, coverage, log.
//!
//! A sink never fails or blocks the run: a message is only built when a client is
//! subscribed to its topic, and nothing here panics. The scene is static except for
//! the landmarks, so it is sent again whenever a client subscribes to it and every
//! [`SCENE_PERIOD`] s of run time.

use crate::config::Config;
use crate::geometry::Pose2;
use crate::metrics::coverage::{CellClass, CoverageMap};
use crate::runlog::foxglove::{ellipse_95, BASE_FRAME, MAP_FRAME};
use crate::runlog::sink::Sink;
use crate::runlog::{nanos, Level, Record};
use crate::time::Time;
use ::foxglove::bytes::Bytes;
use ::foxglove::messages::{
    packed_element_field::NumericType, ArrowPrimitive, Color, CompressedImage, CubePrimitive,
    CylinderPrimitive, FrameTransform, Grid, Log, PackedElementField, Pose, PoseInFrame,
    Quaternion, SceneEntity, SceneUpdate, TextPrimitive, Timestamp, Vector2, Vector3,
};
use ::foxglove::websocket::{ChannelView, Client, ServerListener};
use ::foxglove::{Channel, Context, FoxgloveError, WebSocketServer, WebSocketServerHandle};
use nalgebra::Matrix3;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// The topics served, each with its Foxglove schema.
pub mod topics {
    /// Estimated robot pose (`foxglove.PoseInFrame`).
    pub const POSE: &str = "/roomba/pose";
    /// `map` -> `base_link` (`foxglove.FrameTransform`).
    pub const TF: &str = "/tf";
    /// The 95 % position ellipse of the estimate (`foxglove.SceneUpdate`).
    pub const POSE_ELLIPSE: &str = "/roomba/pose_ellipse";
    /// Walls, obstacles, placed tags, landmark estimates, true robot
    /// (`foxglove.SceneUpdate`).
    pub const SCENE: &str = "/roomba/scene";
    /// Logged camera frames, PNG (`foxglove.CompressedImage`).
    pub const CAMERA: &str = "/roomba/camera";
    /// Estimated coverage so far (`foxglove.Grid`, one u8 field `visits`).
    pub const COVERAGE: &str = "/roomba/coverage";
    /// Events and collisions (`foxglove.Log`).
    pub const LOG: &str = "/roomba/log";
    /// Every topic, in the order above.
    pub const ALL: [&str; 7] = [POSE, TF, POSE_ELLIPSE, SCENE, CAMERA, COVERAGE, LOG];
}

/// The address `--live` binds without one (loopback: only this machine sees the run).
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";
/// The whole scene is re-sent at least this often, s of run time.
pub const SCENE_PERIOD: f64 = 5.0;
/// The coverage grid is sent at most this often, s of run time.
pub const COVERAGE_PERIOD: f64 = 1.0;
/// The true robot (simulation) is sent at most this often, s of run time.
const TRUTH_PERIOD: f64 = 0.1;
/// Coverage cells are at least this large, m (a grid of the room under 10^5 cells).
const MIN_COVERAGE_CELL: f64 = 0.02;
/// Consecutive estimates further apart than this are not joined in the coverage map,
/// m (a relocalization jump is not a sweep).
const MAX_COVERAGE_JOIN: f64 = 0.5;
/// Coverage cell value of a wall or obstacle (free cells hold their visit count, at
/// most `OBSTACLE_CELL - 1`).
pub const OBSTACLE_CELL: u8 = 255;
/// Drawn wall thickness and height, m.
const WALL_THICKNESS: f64 = 0.02;
const WALL_HEIGHT: f64 = 0.3;
/// Drawn obstacle height, m.
const OBSTACLE_HEIGHT: f64 = 0.3;
/// Drawn tag plate thickness, m.
const TAG_THICKNESS: f64 = 0.01;
/// Covariance disc thickness, m.
const ELLIPSE_THICKNESS: f64 = 0.002;
/// Queued messages per client before the oldest are dropped.
const BACKLOG: usize = 256;

/// Errors starting the live view.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The server could not listen on the address (in use, not this machine's, ...).
    #[error("live view: cannot serve on {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// Why.
        source: FoxgloveError,
    },
}

/// What the server's clients are subscribed to (updated from the server's threads).
#[derive(Debug, Default)]
struct Subscriptions {
    /// Subscriptions over all clients and topics.
    count: Mutex<usize>,
    /// Signalled when `count` changes.
    changed: Condvar,
    /// A client subscribed to the scene: the next record sends the whole scene.
    scene: AtomicBool,
    /// A client subscribed to the coverage: the next estimate sends the grid.
    coverage: AtomicBool,
    /// Mirrors `count` for a lock-free read.
    fast: AtomicUsize,
}

impl Subscriptions {
    fn add(&self, delta: isize) {
        // A poisoned lock only means a waiter panicked; the count is still right.
        let mut n = self.count.lock().unwrap_or_else(|p| p.into_inner());
        *n = n.saturating_add_signed(delta);
        self.fast.store(*n, Ordering::Relaxed);
        self.changed.notify_all();
    }
}

/// The server's listener: counts subscriptions and flags late joiners. Called from the
/// server's tasks, so it only touches atomics and a short lock.
struct Listener(Arc<Subscriptions>);

impl ServerListener for Listener {
    fn on_subscribe(&self, _client: Client, channel: ChannelView) {
        match channel.topic() {
            topics::SCENE => self.0.scene.store(true, Ordering::Release),
            topics::COVERAGE => self.0.coverage.store(true, Ordering::Release),
            _ => {}
        }
        self.0.add(1);
    }

    // Also called when a client disconnects and when the server stops.
    fn on_unsubscribe(&self, _client: Client, _channel: ChannelView) {
        self.0.add(-1);
    }
}

/// A cheap handle on the live view's subscription count, usable from another thread
/// while the sink is inside a runner.
#[derive(Debug, Clone)]
pub struct LiveWatch(Arc<Subscriptions>);

impl LiveWatch {
    /// Subscriptions now, over all clients and topics.
    pub fn subscriptions(&self) -> usize {
        self.0.fast.load(Ordering::Relaxed)
    }

    /// Wait until there are at least `n` subscriptions or `timeout` passes; true if
    /// there are.
    pub fn wait_for_subscriptions(&self, n: usize, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let mut count = self.0.count.lock().unwrap_or_else(|p| p.into_inner());
        while *count < n {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            count = match self.0.changed.wait_timeout(count, left) {
                Ok((c, _)) => c,
                Err(p) => p.into_inner().0,
            };
        }
        true
    }
}

/// The typed channels, one per topic.
struct Channels {
    pose: Channel<PoseInFrame>,
    tf: Channel<FrameTransform>,
    ellipse: Channel<SceneUpdate>,
    scene: Channel<SceneUpdate>,
    camera: Channel<CompressedImage>,
    coverage: Channel<Grid>,
    log: Channel<Log>,
}

impl Channels {
    fn new(ctx: &Arc<Context>) -> Channels {
        Channels {
            pose: ctx.channel_builder(topics::POSE).build(),
            tf: ctx.channel_builder(topics::TF).build(),
            ellipse: ctx.channel_builder(topics::POSE_ELLIPSE).build(),
            scene: ctx.channel_builder(topics::SCENE).build(),
            camera: ctx.channel_builder(topics::CAMERA).build(),
            coverage: ctx.channel_builder(topics::COVERAGE).build(),
            log: ctx.channel_builder(topics::LOG).build(),
        }
    }
}

/// Serves a run live; see the module documentation. Stops its server on
/// [`LiveSink::close`] or when dropped.
pub struct LiveSink {
    /// The server; `None` once stopped.
    server: Option<WebSocketServerHandle>,
    /// The address actually bound.
    addr: SocketAddr,
    /// Owns the channels; dropped after the server.
    _ctx: Arc<Context>,
    channels: Channels,
    subs: Arc<Subscriptions>,
    /// The walls, obstacles and placed tags (timestamps set when sent).
    static_scene: Vec<SceneEntity>,
    /// The latest landmark estimates as entities.
    landmarks: Vec<SceneEntity>,
    /// The robot footprint (length, width), m, for the true robot.
    footprint: (f64, f64),
    /// Estimated coverage so far.
    coverage: CoverageMap,
    /// The previous estimate fed into `coverage`.
    last_pose: Option<Pose2>,
    /// Run time the scene, the coverage and the truth were last sent.
    scene_sent: Option<Time>,
    coverage_sent: Option<Time>,
    truth_sent: Option<Time>,
    /// The latest record time seen.
    now: Time,
}

impl LiveSink {
    /// Start serving on `addr` (port 0: any free port) the world of `cfg`.
    pub fn start(addr: SocketAddr, cfg: &Config) -> Result<LiveSink, LiveError> {
        let ctx = Context::new();
        let channels = Channels::new(&ctx);
        let subs = Arc::new(Subscriptions::default());
        let server = WebSocketServer::new()
            .context(&ctx)
            .name("roomba")
            .bind(addr.ip().to_string(), addr.port())
            .listener(Arc::new(Listener(subs.clone())))
            .message_backlog_size(BACKLOG)
            .start_blocking()
            .map_err(|source| LiveError::Bind { addr, source })?;
        let bound = SocketAddr::new(addr.ip(), server.port());
        Ok(LiveSink {
            server: Some(server),
            addr: bound,
            _ctx: ctx,
            channels,
            subs,
            static_scene: static_scene(cfg),
            landmarks: Vec::new(),
            footprint: (cfg.robot.length, cfg.robot.width),
            coverage: CoverageMap::new(
                &cfg.world,
                &cfg.robot,
                cfg.robot.radius + cfg.planner.margin,
                cfg.coverage.cell.max(MIN_COVERAGE_CELL),
                None,
            ),
            last_pose: None,
            scene_sent: None,
            coverage_sent: None,
            truth_sent: None,
            now: 0.0,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.addr.port()
    }

    /// The address the server listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The URL a Foxglove client opens.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    /// A handle on the subscription count, for another thread.
    pub fn watch(&self) -> LiveWatch {
        LiveWatch(self.subs.clone())
    }

    /// Stop the server (clients are disconnected) and wait until it has stopped.
    pub fn close(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        if let Some(server) = self.server.take() {
            server.stop().wait_blocking();
        }
    }

    /// Send the whole scene (static part and landmarks) if anyone listens.
    fn send_scene(&mut self, t: Time) {
        self.scene_sent = Some(t);
        if !self.channels.scene.has_sinks() {
            return;
        }
        let ts = timestamp(t);
        let entities = self
            .static_scene
            .iter()
            .chain(&self.landmarks)
            .map(|e| SceneEntity {
                timestamp: Some(ts),
                ..e.clone()
            })
            .collect();
        log_at(&self.channels.scene, scene_update(entities), t);
    }

    fn estimate(&mut self, t: Time, pose: &Pose2, cov: &Matrix3<f64>) {
        // The coverage accumulates whether or not anyone watches: a client that joins
        // late sees the whole run's coverage.
        match self.last_pose {
            Some(a) if a.distance(pose) <= MAX_COVERAGE_JOIN => {
                self.coverage.add_trajectory(&[a, *pose]);
            }
            _ => self.coverage.add_trajectory(&[*pose]),
        }
        self.last_pose = Some(*pose);
        let ch = &self.channels;
        let ts = timestamp(t);
        if ch.pose.has_sinks() {
            let msg = PoseInFrame {
                timestamp: Some(ts),
                frame_id: MAP_FRAME.into(),
                pose: Some(pose3(pose, 0.0)),
            };
            log_at(&ch.pose, msg, t);
        }
        if ch.tf.has_sinks() {
            let msg = FrameTransform {
                timestamp: Some(ts),
                parent_frame_id: MAP_FRAME.into(),
                child_frame_id: BASE_FRAME.into(),
                translation: Some(Vector3 {
                    x: pose.x,
                    y: pose.y,
                    z: 0.0,
                }),
                rotation: Some(yaw_quat(pose.yaw)),
            };
            log_at(&ch.tf, msg, t);
        }
        if ch.ellipse.has_sinks() {
            let (major, minor, angle) = ellipse_95(cov);
            let disc = CylinderPrimitive {
                pose: Some(pose3(&Pose2::new(pose.x, pose.y, angle), 0.0)),
                size: Some(Vector3 {
                    x: 2.0 * major,
                    y: 2.0 * minor,
                    z: ELLIPSE_THICKNESS,
                }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: Some(rgba(1.0, 0.6, 0.0, 0.4)),
            };
            let e = SceneEntity {
                cylinders: vec![disc],
                ..entity(ts, "pose_ellipse")
            };
            log_at(&ch.ellipse, scene_update(vec![e]), t);
        }
        let wanted = self.subs.coverage.swap(false, Ordering::Acquire);
        if wanted || due(self.coverage_sent, t, COVERAGE_PERIOD) {
            self.coverage_sent = Some(t);
            if ch.coverage.has_sinks() {
                log_at(&ch.coverage, coverage_grid(ts, &self.coverage), t);
            }
        }
    }

    fn landmarks(&mut self, t: Time, tags: &[(u32, Pose2, Matrix3<f64>)]) {
        let ts = timestamp(t);
        self.landmarks = tags
            .iter()
            .map(|(id, p, cov)| landmark_entity(ts, *id, p, cov))
            .collect();
        if self.channels.scene.has_sinks() {
            log_at(
                &self.channels.scene,
                scene_update(self.landmarks.clone()),
                t,
            );
        }
    }

    fn truth(&mut self, t: Time, pose: &Pose2) {
        if !due(self.truth_sent, t, TRUTH_PERIOD) || !self.channels.scene.has_sinks() {
            return;
        }
        self.truth_sent = Some(t);
        let (l, w) = self.footprint;
        let e = SceneEntity {
            cubes: vec![CubePrimitive {
                pose: Some(pose3(pose, 0.05)),
                size: Some(Vector3 { x: l, y: w, z: 0.1 }),
                color: Some(rgba(0.6, 0.15, 0.6, 0.5)),
            }],
            ..entity(timestamp(t), "truth")
        };
        log_at(&self.channels.scene, scene_update(vec![e]), t);
    }

    fn log(&self, t: Time, level: Level, text: String) {
        if !self.channels.log.has_sinks() {
            return;
        }
        let msg = Log {
            timestamp: Some(timestamp(t)),
            level: i32::from(level.foxglove()),
            message: text,
            name: "roomba".into(),
            file: String::new(),
            line: 0,
        };
        log_at(&self.channels.log, msg, t);
    }
}

impl Sink for LiveSink {
    fn put(&mut self, rec: Record) {
        if let Some(t) = rec.time() {
            if t.is_finite() {
                self.now = t;
            }
        }
        let t = self.now;
        // A client that just subscribed to the scene gets all of it; so does everyone,
        // now and then.
        if self.subs.scene.swap(false, Ordering::Acquire) || due(self.scene_sent, t, SCENE_PERIOD) {
            self.send_scene(t);
        }
        match rec {
            Record::Estimate { t, estimate } => self.estimate(t, &estimate.pose, &estimate.cov),
            Record::Landmarks { t, tags } => self.landmarks(t, &tags),
            Record::Truth { t, pose } => self.truth(t, &pose),
            Record::Frame { t, png, .. } => {
                if self.channels.camera.has_sinks() {
                    let msg = CompressedImage {
                        timestamp: Some(timestamp(t)),
                        frame_id: "camera".into(),
                        data: Bytes::from(png),
                        format: "png".into(),
                    };
                    log_at(&self.channels.camera, msg, t);
                }
            }
            Record::Event { t, level, text } => self.log(t, level, text),
            Record::Collision { t, pose, with } => self.log(
                t,
                Level::Warn,
                format!(
                    "collision with {with} at ({:.3}, {:.3}, {:.3} rad)",
                    pose.x, pose.y, pose.yaw
                ),
            ),
            Record::Meta { .. }
            | Record::Detections { .. }
            | Record::Command { .. }
            | Record::Pwm { .. }
            | Record::TrueTags { .. }
            | Record::Progress { .. }
            | Record::Stats { .. } => {}
        }
    }
}

impl Drop for LiveSink {
    // A dropped server handle would leave the server running: stop it.
    fn drop(&mut self) {
        self.stop();
    }
}

/// True when something last done at `last` is due again at `t`, `period` later (also
/// when time went backwards).
fn due(last: Option<Time>, t: Time, period: f64) -> bool {
    match last {
        None => true,
        Some(l) => t - l >= period || t < l,
    }
}

fn log_at<T: ::foxglove::Encode>(ch: &Channel<T>, msg: T, t: Time) {
    ch.log_with_time(&msg, nanos(t));
}

/// Foxglove time of `t` seconds (negative and non-finite: 0; beyond 2106: the last).
pub fn timestamp(t: Time) -> Timestamp {
    let ns = nanos(t);
    u32::try_from(ns / 1_000_000_000)
        .ok()
        .and_then(|s| Timestamp::new_checked(s, (ns % 1_000_000_000) as u32))
        .unwrap_or(Timestamp::MAX)
}

fn yaw_quat(yaw: f64) -> Quaternion {
    let (s, c) = (0.5 * yaw).sin_cos();
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: s,
        w: c,
    }
}

fn pose3(p: &Pose2, z: f64) -> Pose {
    Pose {
        position: Some(Vector3 { x: p.x, y: p.y, z }),
        orientation: Some(yaw_quat(p.yaw)),
    }
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn scene_update(entities: Vec<SceneEntity>) -> SceneUpdate {
    SceneUpdate {
        deletions: vec![],
        entities,
    }
}

/// An empty entity in `map` (lifetime 0: until replaced).
fn entity(ts: Timestamp, id: &str) -> SceneEntity {
    SceneEntity {
        timestamp: Some(ts),
        frame_id: MAP_FRAME.into(),
        id: id.into(),
        ..Default::default()
    }
}

fn label(at: &Pose2, z: f64, text: String) -> TextPrimitive {
    TextPrimitive {
        pose: Some(pose3(at, z)),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: Some(rgba(0.1, 0.1, 0.1, 1.0)),
        text,
    }
}

fn cube(center: &Pose2, z: f64, size: [f64; 3], color: Color) -> CubePrimitive {
    CubePrimitive {
        pose: Some(pose3(center, z)),
        size: Some(Vector3 {
            x: size[0],
            y: size[1],
            z: size[2],
        }),
        color: Some(color),
    }
}

/// Entity id of obstacle `i`, wall `i`, placed tag `id` and landmark `id`.
pub fn obstacle_id(i: usize) -> String {
    format!("obstacle/{i}")
}
/// See [`obstacle_id`].
pub fn wall_id(i: usize) -> String {
    format!("wall/{i}")
}
/// See [`obstacle_id`].
pub fn tag_id(id: u32) -> String {
    format!("tag/{id}")
}
/// See [`obstacle_id`].
pub fn landmark_id(id: u32) -> String {
    format!("landmark/{id}")
}

/// Walls (outside the room, so the floor stays whole), obstacles as cubes, and the
/// tags as the config places them (thin plates, labelled with their ids).
fn static_scene(cfg: &Config) -> Vec<SceneEntity> {
    let w = &cfg.world;
    let ts = timestamp(0.0);
    let (t, h) = (WALL_THICKNESS, WALL_HEIGHT);
    let grey = || rgba(0.55, 0.55, 0.6, 0.9);
    let walls = [
        (Pose2::new(w.width / 2.0, -t / 2.0, 0.0), w.width + 2.0 * t),
        (
            Pose2::new(w.width / 2.0, w.height + t / 2.0, 0.0),
            w.width + 2.0 * t,
        ),
        (Pose2::new(-t / 2.0, w.height / 2.0, 0.0), w.height),
        (Pose2::new(w.width + t / 2.0, w.height / 2.0, 0.0), w.height),
    ];
    let mut out: Vec<SceneEntity> = walls
        .iter()
        .enumerate()
        .map(|(i, (p, len))| {
            let size = if i < 2 { [*len, t, h] } else { [t, *len, h] };
            SceneEntity {
                cubes: vec![cube(p, h / 2.0, size, grey())],
                ..entity(ts, &wall_id(i))
            }
        })
        .collect();
    out.extend(w.obstacles.iter().enumerate().map(|(i, o)| SceneEntity {
        cubes: vec![cube(
            &o.pose(),
            OBSTACLE_HEIGHT / 2.0,
            [o.size.x, o.size.y, OBSTACLE_HEIGHT],
            rgba(0.45, 0.35, 0.3, 0.9),
        )],
        ..entity(ts, &obstacle_id(i))
    }));
    out.extend(w.tags.iter().map(|tag| SceneEntity {
        cubes: vec![cube(
            &tag.pose,
            tag.height,
            [TAG_THICKNESS, tag.size, tag.size],
            rgba(0.1, 0.1, 0.1, 1.0),
        )],
        texts: vec![label(&tag.pose, tag.height + tag.size, tag.id.to_string())],
        ..entity(ts, &tag_id(tag.id))
    }));
    out
}

/// A landmark estimate: an arrow along the tag's normal, its 95 % ellipse, its id.
fn landmark_entity(ts: Timestamp, id: u32, p: &Pose2, cov: &Matrix3<f64>) -> SceneEntity {
    let (major, minor, angle) = ellipse_95(cov);
    let blue = |a| rgba(0.2, 0.4, 0.9, a);
    SceneEntity {
        arrows: vec![ArrowPrimitive {
            pose: Some(pose3(p, 0.02)),
            shaft_length: 0.1,
            shaft_diameter: 0.015,
            head_length: 0.04,
            head_diameter: 0.04,
            color: Some(blue(1.0)),
        }],
        cylinders: vec![CylinderPrimitive {
            pose: Some(pose3(&Pose2::new(p.x, p.y, angle), 0.0)),
            size: Some(Vector3 {
                x: 2.0 * major,
                y: 2.0 * minor,
                z: ELLIPSE_THICKNESS,
            }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(blue(0.35)),
        }],
        texts: vec![label(p, 0.1, format!("{id} (est.)"))],
        ..entity(ts, &landmark_id(id))
    }
}

/// The coverage map as a grid over the room, cell (0, 0) at the `map` origin, one u8
/// per cell: visits (saturating), or [`OBSTACLE_CELL`] for a wall or obstacle.
fn coverage_grid(ts: Timestamp, m: &CoverageMap) -> Grid {
    let cells: Vec<u8> = m
        .class
        .iter()
        .zip(&m.visits)
        .map(|(c, v)| match c {
            CellClass::Obstacle => OBSTACLE_CELL,
            _ => u8::try_from(*v)
                .unwrap_or(OBSTACLE_CELL - 1)
                .min(OBSTACLE_CELL - 1),
        })
        .collect();
    let columns = u32::try_from(m.nx).unwrap_or(u32::MAX);
    Grid {
        timestamp: Some(ts),
        frame_id: MAP_FRAME.into(),
        pose: Some(pose3(&Pose2::new(0.0, 0.0, 0.0), 0.0)),
        column_count: columns,
        cell_size: Some(Vector2 {
            x: m.cell,
            y: m.cell,
        }),
        row_stride: columns,
        cell_stride: 1,
        fields: vec![PackedElementField {
            name: "visits".into(),
            offset: 0,
            r#type: NumericType::Uint8 as i32,
        }],
        data: Bytes::from(cells),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn config() -> Config {
        let text = concat!(
            include_str!("../../tests/data/small_room.toml"),
            "[[world.obstacles]]\ncenter = [0.75, 0.75]\nsize = [0.2, 0.1]\n"
        );
        Config::parse(text, Path::new("room.toml")).unwrap()
    }

    #[test]
    fn an_address_in_use_is_a_clear_error() {
        let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = taken.local_addr().unwrap();
        let err = LiveSink::start(addr, &config())
            .err()
            .expect("address in use");
        let text = err.to_string();
        assert!(text.contains(&addr.to_string()), "{text}");
        assert!(text.contains("cannot serve"), "{text}");
    }

    #[test]
    fn serves_on_an_ephemeral_port_and_closes() {
        let live = LiveSink::start("127.0.0.1:0".parse().unwrap(), &config()).unwrap();
        assert_ne!(live.port(), 0);
        assert_eq!(live.url(), format!("ws://127.0.0.1:{}", live.port()));
        assert_eq!(live.watch().subscriptions(), 0);
        live.close();
    }

    #[test]
    fn the_scene_has_walls_obstacles_and_tags() {
        let cfg = config();
        let s = static_scene(&cfg);
        let ids: Vec<&str> = s.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(
            &ids[..5],
            &["wall/0", "wall/1", "wall/2", "wall/3", "obstacle/0"]
        );
        assert_eq!(ids.len(), 5 + cfg.world.tags.len());
        let o = s[4].cubes[0].size.unwrap();
        assert_eq!((o.x, o.y), (0.2, 0.1));
    }

    #[test]
    fn coverage_cells_hold_visits_and_obstacles() {
        let cfg = config();
        let mut m = CoverageMap::new(&cfg.world, &cfg.robot, 0.2, 0.05, None);
        m.add_pose(&Pose2::new(0.4, 0.4, 0.0));
        let g = coverage_grid(timestamp(1.0), &m);
        assert_eq!(g.data.len(), m.nx * m.ny);
        assert_eq!(g.row_stride as usize, m.nx);
        let at = |x: f64, y: f64| g.data[(y / 0.05) as usize * m.nx + (x / 0.05) as usize];
        assert_eq!(at(0.41, 0.41), 1);
        assert_eq!(at(1.2, 1.2), 0);
        assert_eq!(at(0.76, 0.76), OBSTACLE_CELL);
    }

    #[test]
    fn timestamps_are_nanoseconds_of_run_time() {
        let ts = timestamp(12.25);
        assert_eq!((ts.sec(), ts.nsec()), (12, 250_000_000));
        assert_eq!(timestamp(f64::NAN).total_nanos(), 0);
        assert_eq!(timestamp(-1.0).total_nanos(), 0);
        assert_eq!(timestamp(1e30), Timestamp::MAX);
    }

    #[test]
    fn records_without_subscribers_cost_nothing_and_never_panic() {
        let mut live = LiveSink::start("127.0.0.1:0".parse().unwrap(), &config()).unwrap();
        let cov = Matrix3::from_diagonal_element(f64::NAN);
        for t in [0.0, f64::NAN, -3.0, 1e300] {
            let estimate = crate::msg::PoseEstimate {
                pose: Pose2::new(t, 0.5, 0.0),
                cov,
            };
            live.put(Record::Estimate { t, estimate });
            live.put(Record::Truth {
                t,
                pose: Pose2::new(0.5, t, 0.0),
            });
            live.put(Record::Event {
                t,
                level: Level::Error,
                text: "x".into(),
            });
        }
        live.close();
    }
}
