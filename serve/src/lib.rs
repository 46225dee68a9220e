//! The policy server: a trained checkpoint driving robots over gRPC
//! (`navthinker/policy/v1/policy.proto`, the contract robots are written
//! against).
//!
//! * [`camera`]: the camera rule, a robot's depth frame reprojected into the
//!   policy's square view, missing readings and the parts outside the
//!   robot's view shown as an empty room.
//! * [`engine`]: the inference thread, owning the networks and every
//!   session (the evaluator's per-robot state: recurrent state, previous
//!   action, world-model context), batching the acts of a short window into
//!   one forward pass, closing idle sessions.
//! * [`PolicyService`]: the gRPC service in front of it; [`serve`] runs it.

pub mod camera;
pub mod engine;
pub mod log;

use std::path::Path;
use std::sync::mpsc;
use std::time::Instant;

use navthinker_proto::policy::{self as pb, policy_server::Policy};
use navthinker_proto::{POLICY_MAX_MESSAGE_BYTES, TokenCheck};
use tokio::sync::oneshot;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

pub use engine::{Job, PolicyDesc, ServeOptions};

/// Why a request failed (each maps to one gRPC code).
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Exhausted(String),
    #[error("the server is shutting down")]
    Gone,
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Status {
        match e {
            ServeError::Invalid(m) => Status::invalid_argument(m),
            ServeError::NotFound(m) => Status::not_found(m),
            ServeError::Exhausted(m) => Status::resource_exhausted(m),
            ServeError::Gone => Status::unavailable("the server is shutting down"),
        }
    }
}

/// The networks of `checkpoint` and what they were trained for.
pub fn load(
    checkpoint: &Path,
) -> Result<(navthinker_learner::ActingNets, PolicyDesc), navthinker_train::TrainError> {
    let (nets, cfg) = navthinker_train::load_checkpoint_agent(
        checkpoint,
        &navthinker_train::ConfigLayers::default(),
    )?;
    let update = update_of(checkpoint);
    let e = &cfg.env;
    let camera = camera::PolicyCamera {
        side: e.depth.resolution,
        hfov_degrees: e.depth.hfov_degrees,
        height_m: e.depth.height,
        max_depth_m: e.depth.max_depth,
    };
    let info = pb::PolicyInfo {
        method: cfg.train.method.to_string(),
        checkpoint: checkpoint.display().to_string(),
        update,
        side: e.depth.resolution as u32,
        hfov_degrees: e.depth.hfov_degrees,
        camera_height_m: e.depth.height,
        max_depth_m: e.depth.max_depth,
        forward_step_m: e.robot.forward_step,
        turn_degrees: e.robot.turn_degrees,
        control_period_s: e.step_seconds,
        actions: ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"].map(String::from).to_vec(),
        lookahead: nets.ac.lookahead.is_some(),
        max_sessions: 0,
        idle_timeout_s: 0.0,
    };
    let presence_threshold = cfg.train.traj_reward.presence_threshold;
    Ok((nets, PolicyDesc { info, camera, step_seconds: e.step_seconds, presence_threshold }))
}

/// The update a checkpoint file names (`ckpt-<update>.mcap`), 0 when it does not.
fn update_of(p: &Path) -> u64 {
    navthinker_runfiles::checkpoint_update(p).unwrap_or(0)
}

/// The gRPC service: each rpc is a job for the inference thread.
#[derive(Debug, Clone)]
pub struct PolicyService {
    jobs: mpsc::Sender<Job>,
    info: pb::PolicyInfo,
}

impl PolicyService {
    /// Starts the inference thread for `nets` and returns the service in front of it.
    pub fn start(
        nets: navthinker_learner::ActingNets,
        mut desc: PolicyDesc,
        opts: ServeOptions,
    ) -> PolicyService {
        desc.info.max_sessions = opts.max_sessions as u32;
        desc.info.idle_timeout_s = opts.idle_timeout.as_secs_f32();
        let info = desc.info.clone();
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name("policy".into())
            .spawn(move || engine::run(nets, desc, opts, rx))
            .expect("spawning the inference thread");
        PolicyService { jobs: tx, info }
    }

    async fn ask<T>(&self, make: impl FnOnce(engine::Reply<T>) -> Job) -> Result<T, Status> {
        let (tx, rx) = oneshot::channel();
        self.jobs.send(make(tx)).map_err(|_| Status::from(ServeError::Gone))?;
        Ok(rx.await.map_err(|_| Status::from(ServeError::Gone))??)
    }

    /// Closes every session (their logs finished) and stops the inference thread.
    pub async fn shutdown(&self) -> Result<(), Status> {
        self.ask(Job::Shutdown).await
    }
}

type ActStream =
    std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::ActReply, Status>> + Send>>;

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn describe(
        &self,
        _: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::PolicyInfo>, Status> {
        Ok(Response::new(self.info.clone()))
    }

    async fn open(&self, r: Request<pb::OpenRequest>) -> Result<Response<pb::OpenReply>, Status> {
        let req = r.into_inner();
        self.ask(|tx| Job::Open(req, tx)).await.map(Response::new)
    }

    async fn act(&self, r: Request<pb::ActRequest>) -> Result<Response<pb::ActReply>, Status> {
        let (req, t) = (r.into_inner(), Instant::now());
        self.ask(|tx| Job::Act(req, t, tx)).await.map(Response::new)
    }

    type ActStreamStream = ActStream;

    async fn act_stream(
        &self,
        r: Request<Streaming<pb::ActRequest>>,
    ) -> Result<Response<ActStream>, Status> {
        let mut inbound = r.into_inner();
        let me = self.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let result = match msg {
                    Ok(req) => {
                        let t = Instant::now();
                        me.ask(|reply| Job::Act(req, t, reply)).await
                    }
                    Err(s) => Err(s),
                };
                let failed = result.is_err();
                if tx.send(result).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn reset(
        &self,
        r: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetReply>, Status> {
        let id = r.into_inner().session_id;
        self.ask(|tx| Job::Reset(id, tx)).await.map(Response::new)
    }

    async fn close(
        &self,
        r: Request<pb::CloseRequest>,
    ) -> Result<Response<pb::CloseReply>, Status> {
        let id = r.into_inner().session_id;
        self.ask(|tx| Job::Close(id, tx)).await.map(Response::new)
    }
}

/// Serves `svc` on `listener` until `shutdown` resolves; `token` is required
/// of every call when given.
pub async fn serve(
    svc: PolicyService,
    listener: tokio::net::TcpListener,
    token: Option<String>,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let server = pb::policy_server::PolicyServer::new(svc)
        .max_decoding_message_size(POLICY_MAX_MESSAGE_BYTES)
        .max_encoding_message_size(POLICY_MAX_MESSAGE_BYTES);
    let svc = tonic::service::interceptor::InterceptedService::new(server, TokenCheck(token));
    // Nagle off on every accepted connection (the builder's setting covers only listeners it binds
    // itself): a small reply must not wait for the client's delayed ACK.
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener).map(|s| {
        if let Ok(s) = &s {
            let _ = s.set_nodelay(true);
        }
        s
    });
    tonic::transport::Server::builder()
        .add_service(svc)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
}
