//! The inference thread: it owns the networks and every session, and runs
//! the acts that arrive within a short window as one forward pass. Every
//! request reaches it through one channel, in order, so sessions need no
//! locks and a request either changes its session or (failing) nothing.

use std::collections::HashMap;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use navthinker_learner::acting::Acted;
use navthinker_learner::{ActingNets, ActionChoice, Context, Observation};
use navthinker_proto::policy::{self as pb, act_request::Goal};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::oneshot;

use navthinker_env::episode::wrap_angle;
use navthinker_env::sim::Action;

use crate::ServeError;
use crate::camera::{CameraPlan, PolicyCamera};
use crate::log::{ActScene, SessionLog};
use navthinker_analysis::foxglove::{Lookahead, Motion};

/// How the server batches, bounds and logs its sessions.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeOptions {
    pub max_sessions: usize,
    /// A session that sends nothing for this long is closed.
    pub idle_timeout: Duration,
    /// Acts arriving within this window of the first one run in one forward pass.
    pub batch_window: Duration,
    /// At most this many acts per forward pass.
    pub max_batch: usize,
    /// One MCAP file per session here (`log`), if given.
    pub log_dir: Option<std::path::PathBuf>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            max_sessions: 64,
            idle_timeout: Duration::from_secs(30),
            batch_window: Duration::from_millis(2),
            max_batch: 64,
            log_dir: None,
        }
    }
}

/// What the networks were trained for.
#[derive(Debug, Clone)]
pub struct PolicyDesc {
    pub info: pb::PolicyInfo,
    pub camera: PolicyCamera,
    pub step_seconds: f32,
    pub presence_threshold: f32,
}

pub type Reply<T> = oneshot::Sender<Result<T, ServeError>>;

/// One request for the inference thread.
#[derive(Debug)]
pub enum Job {
    Open(pb::OpenRequest, Reply<pb::OpenReply>),
    Act(pb::ActRequest, Instant, Reply<pb::ActReply>),
    Reset(String, Reply<pb::ResetReply>),
    Close(String, Reply<pb::CloseReply>),
    /// Close every session (finishing its log) and stop.
    Shutdown(Reply<()>),
}

struct Session {
    log: Option<SessionLog>,
    plan: CameraPlan,
    summary: bool,
    choice: ActionChoice,
    rng: ChaCha8Rng,
    hidden: Vec<f32>,
    prev: i64,
    keep: f32,
    ctx: Option<Context>,
    step: u64,
    period: f32,
    last: Instant,
}

/// An act checked and converted, waiting for its forward pass.
struct Pending {
    id: String,
    seq: u64,
    depth: Vec<f32>,
    gps: [f32; 2],
    /// The robot's map pose, when the act gave a map goal (for the log).
    pose: Option<[f32; 3]>,
    received: Instant,
    reply: Reply<pb::ActReply>,
}

/// The inference loop; returns when every sender is gone.
pub fn run(nets: ActingNets, desc: PolicyDesc, opts: ServeOptions, rx: Receiver<Job>) {
    let mut e = Engine {
        nets,
        desc,
        opts,
        sessions: HashMap::new(),
        next_id: 0,
        last_sweep: Instant::now(),
    };
    let mut held: Option<Job> = None;
    loop {
        let job = match held.take() {
            Some(j) => j,
            None => match rx.recv_timeout(Duration::from_millis(500)) {
                Ok(j) => j,
                Err(RecvTimeoutError::Timeout) => {
                    e.sweep();
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => {
                    for (id, s) in e.sessions.drain() {
                        finish_log(&id, s);
                    }
                    return;
                }
            },
        };
        match job {
            Job::Act(req, t, reply) => {
                let mut batch = Vec::new();
                e.admit(req, t, reply, &mut batch);
                // Gather the window's acts; another kind of request (or a second act of a
                // session already in the batch) waits for this batch to run.
                let deadline = Instant::now() + e.opts.batch_window;
                while batch.len() < e.opts.max_batch {
                    let left = deadline.saturating_duration_since(Instant::now());
                    match rx.recv_timeout(left) {
                        Ok(Job::Act(req, t, reply))
                            if !batch.iter().any(|p: &Pending| p.id == req.session_id) =>
                        {
                            e.admit(req, t, reply, &mut batch)
                        }
                        Ok(other) => {
                            held = Some(other);
                            break;
                        }
                        Err(_) => break,
                    }
                }
                e.forward(batch);
            }
            Job::Open(req, reply) => {
                let _ = reply.send(e.open(req));
            }
            Job::Reset(id, reply) => {
                let _ = reply.send(e.reset(&id));
            }
            Job::Close(id, reply) => {
                let _ = reply.send(
                    e.sessions
                        .remove(&id)
                        .map(|s| finish_log(&id, s))
                        .map(|_| pb::CloseReply {})
                        .ok_or_else(|| unknown(&id)),
                );
            }
            Job::Shutdown(reply) => {
                for (id, s) in e.sessions.drain() {
                    finish_log(&id, s);
                }
                let _ = reply.send(Ok(()));
                return;
            }
        }
        e.sweep();
    }
}

/// A checked act: the policy's depth input, its goal features, the robot's map pose (if given).
type Checked = (Vec<f32>, [f32; 2], Option<[f32; 3]>);

/// Row `i` of `n` equal rows of `v` (`None` when `v` is not `n` rows).
fn row_of(v: &[f32], i: usize, n: usize) -> Option<&[f32]> {
    let w = v.len() / n.max(1);
    (w > 0 && v.len() == w * n).then(|| &v[i * w..(i + 1) * w])
}

/// Closes a session's log, if it has one (a failure is a warning: the session is gone either way).
fn finish_log(id: &str, s: Session) {
    if let Some(log) = s.log
        && let Err(e) = log.finish()
    {
        tracing::warn!("session {id}: its log could not be finished: {e}");
    }
}

fn unknown(id: &str) -> ServeError {
    ServeError::NotFound(format!(
        "session `{id}` is not open (never opened, closed, or idle past the timeout)"
    ))
}

struct Engine {
    nets: ActingNets,
    desc: PolicyDesc,
    opts: ServeOptions,
    sessions: HashMap<String, Session>,
    next_id: u64,
    last_sweep: Instant,
}

impl Engine {
    fn fresh_context(&self) -> Option<Context> {
        self.nets.encoder.as_ref().map(|_| Context::new(1, self.nets.history, self.nets.frame))
    }

    fn open(&mut self, req: pb::OpenRequest) -> Result<pb::OpenReply, ServeError> {
        if self.sessions.len() >= self.opts.max_sessions {
            return Err(ServeError::Exhausted(format!(
                "{} sessions are open, the server's limit (--max-sessions)",
                self.sessions.len()
            )));
        }
        let sensor = req.sensor.ok_or_else(|| ServeError::Invalid("sensor: required".into()))?;
        let plan = CameraPlan::new(&sensor, &self.desc.camera)?;
        if !(req.control_period_s.is_finite()
            && req.control_period_s >= 0.0
            && req.control_period_s <= 60.0)
        {
            return Err(ServeError::Invalid(format!(
                "control_period_s: {} must be in [0, 60] s (0: the policy's step time)",
                req.control_period_s
            )));
        }
        self.next_id += 1;
        let id = format!("s{}-{:08x}", self.next_id, ChaCha8Rng::from_os_rng().random::<u32>());
        let (rule, warnings) = (plan.rule.clone(), plan.warnings.clone());
        let hs = self.nets.ac.policy.state_size();
        let period =
            if req.control_period_s > 0.0 { req.control_period_s } else { self.desc.step_seconds };
        tracing::info!("session {id} opened for `{}`: {rule}", req.robot);
        let log = match &self.opts.log_dir {
            Some(dir) => {
                let desc = serde_json::json!({"session_id": id, "robot": req.robot, "sensor": {"width": sensor.width, "height": sensor.height, "hfov_degrees": sensor.hfov_degrees, "unit": sensor.unit, "max_range_m": sensor.max_range_m, "min_range_m": sensor.min_range_m, "height_m": sensor.height_m}, "greedy": req.greedy, "camera_rule": rule, "warnings": warnings, "policy": {"method": self.desc.info.method, "checkpoint": self.desc.info.checkpoint, "update": self.desc.info.update}});
                let motion = Motion {
                    forward: self.desc.info.forward_step_m,
                    turn: self.desc.info.turn_degrees.to_radians(),
                };
                Some(SessionLog::create(dir, &id, self.desc.camera, motion, desc).map_err(|e| {
                    ServeError::Invalid(format!("the server cannot log this session: {e}"))
                })?)
            }
            None => None,
        };
        let s = Session {
            log,
            plan,
            summary: req.lookahead_summary,
            choice: if req.greedy { ActionChoice::Greedy } else { ActionChoice::Sample },
            rng: ChaCha8Rng::seed_from_u64(req.seed),
            hidden: vec![0.0; hs],
            prev: Action::COUNT as i64,
            keep: 0.0,
            ctx: self.fresh_context(),
            step: 0,
            period,
            last: Instant::now(),
        };
        self.sessions.insert(id.clone(), s);
        Ok(pb::OpenReply {
            session_id: id,
            policy: Some(self.desc.info.clone()),
            camera_rule: rule,
            warnings,
        })
    }

    fn reset(&mut self, id: &str) -> Result<pb::ResetReply, ServeError> {
        let ctx = self.fresh_context();
        let s = self.sessions.get_mut(id).ok_or_else(|| unknown(id))?;
        s.hidden.iter_mut().for_each(|x| *x = 0.0);
        s.prev = Action::COUNT as i64;
        s.keep = 0.0;
        s.ctx = ctx;
        s.step = 0;
        s.last = Instant::now();
        Ok(pb::ResetReply {})
    }

    /// Checks one act; a bad one is answered at once and joins no batch.
    fn admit(
        &mut self,
        req: pb::ActRequest,
        received: Instant,
        reply: Reply<pb::ActReply>,
        batch: &mut Vec<Pending>,
    ) {
        match self.check(&req) {
            Ok((depth, gps, pose)) => batch.push(Pending {
                id: req.session_id,
                seq: req.seq,
                depth,
                gps,
                pose,
                received,
                reply,
            }),
            Err(e) => {
                let _ = reply.send(Err(e));
            }
        }
    }

    fn check(&mut self, req: &pb::ActRequest) -> Result<Checked, ServeError> {
        let side = self.desc.camera.side;
        let s = self.sessions.get_mut(&req.session_id).ok_or_else(|| unknown(&req.session_id))?;
        let (gps, pose) = match &req.goal {
            Some(Goal::Polar(p)) => {
                if !(p.rho.is_finite() && p.rho >= 0.0 && p.phi.is_finite()) {
                    return Err(ServeError::Invalid(format!(
                        "goal.polar: rho {} must be a finite distance >= 0 and phi {} finite",
                        p.rho, p.phi
                    )));
                }
                ([p.rho, wrap_angle(p.phi)], None)
            }
            Some(Goal::Map(m)) => {
                if ![m.x, m.y, m.yaw, m.goal_x, m.goal_y].iter().all(|v| v.is_finite()) {
                    return Err(ServeError::Invalid(format!(
                        "goal.map: non-finite value in pose ({}, {}, {}) or goal ({}, {})",
                        m.x, m.y, m.yaw, m.goal_x, m.goal_y
                    )));
                }
                let (dx, dy) = (m.goal_x - m.x, m.goal_y - m.y);
                ([dx.hypot(dy), wrap_angle(dy.atan2(dx) - m.yaw)], Some([m.x, m.y, m.yaw]))
            }
            None => return Err(ServeError::Invalid("goal: give polar or map".into())),
        };
        let mut depth = vec![0.0; side * side];
        s.plan.convert(&req.depth, &mut depth)?;
        s.last = Instant::now();
        Ok((depth, gps, pose))
    }

    /// One forward pass for `batch` (sessions that all exist and appear once).
    fn forward(&mut self, batch: Vec<Pending>) {
        let n = batch.len();
        if n == 0 {
            return;
        }
        let t0 = Instant::now();
        let hs = self.nets.ac.policy.state_size();
        let mut input = self.gather(&batch);
        let acted = self.act_batch(&mut input);
        let compute_ms = t0.elapsed().as_secs_f32() * 1000.0;
        let na = acted.probs.len() / n;
        let pass = Pass { input, acted, t0, compute_ms, n, na, hs };
        for (i, p) in batch.into_iter().enumerate() {
            self.answer(&pass, i, p);
        }
    }

    /// The batch's rows from their sessions (state, context, one uniform each).
    fn gather(&mut self, batch: &[Pending]) -> BatchInput {
        let n = batch.len();
        let (mut depth, mut gps, mut prev, mut keep, mut hidden, mut u) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut ctx =
            self.nets.encoder.as_ref().map(|_| Context::new(n, self.nets.history, self.nets.frame));
        let mut summary = false;
        for (i, p) in batch.iter().enumerate() {
            let s = &mut self.sessions.get_mut(&p.id).expect("checked when admitted");
            depth.extend_from_slice(&p.depth);
            gps.extend_from_slice(&p.gps);
            prev.push(s.prev);
            keep.push(s.keep);
            hidden.extend_from_slice(&s.hidden);
            u.push(s.rng.random::<f32>());
            // A logged session's log draws the imagination.
            summary |= s.summary || s.log.is_some();
            if let (Some(c), Some(sc)) = (ctx.as_mut(), s.ctx.as_ref()) {
                copy_row(sc, 0, c, i);
            }
        }
        BatchInput { depth, gps, prev, keep, hidden, u, ctx, summary }
    }

    /// The networks' step for every row of `input` (its context moves on).
    fn act_batch(&self, input: &mut BatchInput) -> Acted {
        let obs = Observation {
            depth: &input.depth,
            gps: &input.gps,
            prev_action: &input.prev,
            keep: &input.keep,
            human_state: None,
        };
        // Greedy and sampled sessions share the pass: each session's action is picked below from its row's probabilities.
        if input.summary {
            self.nets.act_summarized(
                &obs,
                &input.hidden,
                input.ctx.as_mut(),
                ActionChoice::Greedy,
                &input.u,
                self.desc.presence_threshold,
            )
        } else {
            self.nets.act(
                &obs,
                &input.hidden,
                input.ctx.as_mut(),
                ActionChoice::Greedy,
                None,
                &input.u,
            )
        }
    }

    /// Row `i` of `pass` to its session: pick its action, move the session
    /// on, log the act and send the reply.
    fn answer(&mut self, pass: &Pass, i: usize, p: Pending) {
        let (acted, n, na, hs) = (&pass.acted, pass.n, pass.na, pass.hs);
        let s = self.sessions.get_mut(&p.id).expect("checked when admitted");
        let probs = &acted.probs[i * na..(i + 1) * na];
        let a = match s.choice {
            ActionChoice::Greedy => acted.actions[i] as usize,
            ActionChoice::Sample => navthinker_learner::acting::sample(probs, pass.input.u[i]),
        };
        s.hidden.copy_from_slice(&acted.hidden[i * hs..(i + 1) * hs]);
        if let (Some(c), Some(sc)) = (pass.input.ctx.as_ref(), s.ctx.as_mut()) {
            copy_row(c, i, sc, 0);
        }
        s.prev = a as i64;
        s.keep = 1.0;
        let step = s.step;
        s.step += 1;
        s.last = Instant::now();
        let lookahead = reply_lookahead(acted, i, n, na, s.summary);
        let reply = pb::ActReply {
            session_id: p.id,
            seq: p.seq,
            action: a as i32,
            probs: probs.to_vec(),
            value: acted.values[i],
            lookahead,
            command: Some(command(a, &self.desc.info, s.period)),
            step,
            compute_ms: pass.compute_ms,
            queue_ms: pass.t0.saturating_duration_since(p.received).as_secs_f32() * 1000.0,
            batch: n as u32,
        };
        let lookahead = log_lookahead(acted, i, n, self.desc.presence_threshold);
        let scene = ActScene { pose: p.pose, goal: p.gps, lookahead };
        if let Some(log) = s.log.as_mut()
            && let Err(e) = log.act(&reply, &p.depth, &scene)
        {
            tracing::warn!("session {}: logging stopped: {e}", reply.session_id);
            s.log = None;
        }
        let _ = p.reply.send(Ok(reply));
    }

    /// Closes idle sessions (at most every half second).
    fn sweep(&mut self) {
        if self.last_sweep.elapsed() < Duration::from_millis(500) {
            return;
        }
        self.last_sweep = Instant::now();
        let limit = self.opts.idle_timeout;
        let idle: Vec<String> = self
            .sessions
            .iter()
            .filter(|(_, s)| s.last.elapsed() >= limit)
            .map(|(id, _)| id.clone())
            .collect();
        for id in idle {
            if let Some(s) = self.sessions.remove(&id) {
                tracing::info!("session {id} closed: idle for {:.0} s", limit.as_secs_f32());
                finish_log(&id, s);
            }
        }
    }
}

/// A batch's rows as the networks take them, gathered from the sessions.
struct BatchInput {
    depth: Vec<f32>,
    gps: Vec<f32>,
    prev: Vec<i64>,
    keep: Vec<f32>,
    hidden: Vec<f32>,
    /// One uniform per row, from its session's generator.
    u: Vec<f32>,
    ctx: Option<Context>,
    /// Some session wants the imagination's summary (or logs it).
    summary: bool,
}

/// One forward pass: its input, what it produced, and its timing.
struct Pass {
    input: BatchInput,
    acted: Acted,
    t0: Instant,
    compute_ms: f32,
    /// Rows, actions, recurrent state size.
    n: usize,
    na: usize,
    hs: usize,
}

/// Row `i`'s per-action summary for its reply (sessions that asked, on lookahead methods).
fn reply_lookahead(
    acted: &Acted,
    i: usize,
    n: usize,
    na: usize,
    summary: bool,
) -> Vec<pb::Lookahead> {
    if summary && acted.nearest.len() == n * na {
        (0..na)
            .map(|k| pb::Lookahead {
                action: k as i32,
                nearest_human_m: acted.nearest[i * na + k].min(1.0e6),
                change: acted.change[i * na + k],
            })
            .collect()
    } else {
        Vec::new()
    }
}

/// Row `i`'s predicted humans after each imagined action, for its log (lookahead methods).
fn log_lookahead(acted: &Acted, i: usize, n: usize, threshold: f32) -> Option<Lookahead<'_>> {
    match (
        row_of(&acted.predicted, i, n),
        row_of(&acted.presence, i, n),
        row_of(&acted.nearest, i, n),
    ) {
        (Some(predicted), Some(presence), Some(nearest)) => {
            Some(Lookahead { predicted, presence, nearest, threshold })
        }
        _ => None,
    }
}

/// Row `from` of `a` into row `to` of `b` (same history and frame size).
fn copy_row(a: &Context, from: usize, b: &mut Context, to: usize) {
    let (h, f) = (a.history, a.frame);
    b.z[to * h * f..(to + 1) * h * f].copy_from_slice(&a.z[from * h * f..(from + 1) * h * f]);
    let ha = h.saturating_sub(1);
    b.actions[to * ha..(to + 1) * ha].copy_from_slice(&a.actions[from * ha..(from + 1) * ha]);
    b.valid[to * h..(to + 1) * h].copy_from_slice(&a.valid[from * h..(from + 1) * h]);
}

/// The action as a velocity command held for `period` seconds.
pub fn command(action: usize, info: &pb::PolicyInfo, period: f32) -> pb::Command {
    let w = info.turn_degrees.to_radians() / period;
    let (v, omega) = match action {
        1 => (info.forward_step_m / period, 0.0),
        2 => (0.0, w),
        3 => (0.0, -w),
        _ => (0.0, 0.0),
    };
    pb::Command { v_mps: v, omega_radps: omega, duration_s: period }
}
