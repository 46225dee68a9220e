//! The contract between the NavThinker coordinator and its workers:
//! the generated gRPC code ([`pb`], from
//! `navthinker/coordinator/v1/coordinator.proto`, documented rpc by rpc and
//! field by field), the protocol version, the message limits, the client
//! both sides' tools connect with, the token check (one interceptor on the
//! server, one on the client) and the typed error kinds a worker acts on.

use std::time::Duration;

use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Request, Status};

/// The generated protocol types, client and server.
#[allow(missing_debug_implementations, clippy::all)]
pub mod pb {
    tonic::include_proto!("navthinker.coordinator.v1");
    /// These messages of the .proto are the run files' types (`extern_path`s
    /// in `build.rs`): a rank's stats, the episode records and the metrics
    /// messages are one type from the learner to the file.
    pub use navthinker_runfiles::{
        DepthImage, EpisodeRecord, GenerationSync, Metric, MetricsMessage, RobotRecord, Timestamp,
        TrainEpisode, TrainStats, WarmupMetrics, WorldEval, WorldModelEval,
    };
}

/// The policy server's protocol (`navthinker/policy/v1/policy.proto`): what
/// robots are written against.
#[allow(missing_debug_implementations, clippy::all)]
pub mod policy {
    tonic::include_proto!("navthinker.policy.v1");
}

/// Upper bound on a policy-server message, both directions.
pub const POLICY_MAX_MESSAGE_BYTES: usize = 16 << 20;

/// The policy server's client with the message limit and the token attached.
pub type PolicyClient = policy::policy_client::PolicyClient<InterceptedService<Channel, Auth>>;

/// Connect to a policy server at `addr` (`host:port` or a URI); `token` goes on every call.
pub fn connect_policy(
    addr: &str,
    token: Option<String>,
) -> Result<PolicyClient, tonic::transport::Error> {
    let bare = addr.strip_prefix("http://").unwrap_or(addr);
    let ep = tonic::transport::Endpoint::from_shared(format!("http://{bare}"))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true);
    Ok(policy::policy_client::PolicyClient::with_interceptor(ep.connect_lazy(), Auth(token))
        .max_decoding_message_size(POLICY_MAX_MESSAGE_BYTES)
        .max_encoding_message_size(POLICY_MAX_MESSAGE_BYTES))
}

pub mod credentials;

pub use credentials::{CredentialError, job_token, new_token, read_pem, read_token};
pub use pb::{ErrorKind, JobKind, JobState};

/// Version of the protocol in the `.proto`; a worker of another version is refused.
/// (6: typed metrics messages instead of JSON text; one intent per report
/// (an update, a state sync, the warm-up's end, a stop's checkpoint).
/// 5: evaluated episodes as typed `EpisodeRecord`s instead of JSON text; the
/// coordinator-set stats fields on the wire. 4: checkpoint errors, failed
/// stops, ring suspects, non-finite step counts; the ring's wire version 2
/// with its authenticated handshake.)
pub const PROTOCOL_VERSION: u32 = 6;
/// Upper bound on any message, both directions.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// The coordinator's client with the message limits and the token attached.
pub type Client = pb::coordinator_client::CoordinatorClient<InterceptedService<Channel, Auth>>;

/// How a worker checks the coordinator's TLS certificate.
#[derive(Debug, Clone)]
pub struct ClientTls {
    /// The CA certificate(s) the coordinator's certificate must chain to (PEM).
    pub ca_pem: Vec<u8>,
    /// The name the certificate must carry (default: the host of the address).
    pub domain: Option<String>,
}

/// The coordinator's TLS identity.
#[derive(Debug, Clone)]
pub struct ServerTls {
    /// Certificate chain and private key (PEM).
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
}

impl ServerTls {
    pub fn config(&self) -> tonic::transport::ServerTlsConfig {
        tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(&self.cert_pem, &self.key_pem))
    }
}

/// Connect to a coordinator at `addr` (`host:port` or a URI); `token` goes
/// on every call. Calls carry no deadline of their own: give each one with
/// [`request`].
pub async fn connect(addr: &str, token: Option<String>) -> Result<Client, tonic::transport::Error> {
    connect_with(addr, token, None).await
}

/// [`connect`], over TLS when `tls` is given (the token then never travels in clear).
pub async fn connect_with(
    addr: &str,
    token: Option<String>,
    tls: Option<&ClientTls>,
) -> Result<Client, tonic::transport::Error> {
    let bare =
        addr.strip_prefix("http://").or_else(|| addr.strip_prefix("https://")).unwrap_or(addr);
    let uri = format!("{}://{bare}", if tls.is_some() { "https" } else { "http" });
    let mut ep = tonic::transport::Endpoint::from_shared(uri)?
        .connect_timeout(Duration::from_secs(5))
        .initial_stream_window_size(Some(4 << 20))
        .initial_connection_window_size(Some(8 << 20))
        .tcp_nodelay(true);
    if let Some(t) = tls {
        let mut c = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(&t.ca_pem));
        if let Some(d) = &t.domain {
            c = c.domain_name(d.clone());
        }
        ep = ep.tls_config(c)?;
    }
    // Lazy: the channel connects at its first call and reconnects after a loss, so a
    // worker started before its coordinator (srun's tasks, a restarted coordinator)
    // waits for it through its callers' retries instead of failing here.
    let ch = ep.connect_lazy();
    Ok(pb::coordinator_client::CoordinatorClient::with_interceptor(ch, Auth(token))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// A request that fails with DEADLINE_EXCEEDED when no answer comes within
/// `deadline` (so a hung coordinator never stalls its caller).
pub fn request<T>(msg: T, deadline: Duration) -> Request<T> {
    let mut r = Request::new(msg);
    r.set_timeout(deadline);
    r
}

/// Client side: adds `authorization: Bearer <token>` to every call.
#[derive(Debug, Clone)]
pub struct Auth(pub Option<String>);

impl Interceptor for Auth {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(t) = &self.0 {
            let v = format!("Bearer {t}")
                .parse()
                .map_err(|_| Status::invalid_argument("the token is not valid in a header"))?;
            req.metadata_mut().insert("authorization", v);
        }
        Ok(req)
    }
}

/// Server side: every call must carry the job's token (when it has one),
/// compared in constant time.
#[derive(Debug, Clone)]
pub struct TokenCheck(pub Option<String>);

impl Interceptor for TokenCheck {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.0 else { return Ok(req) };
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .unwrap_or("");
        if constant_time_eq(got.as_bytes(), token.as_bytes()) {
            Ok(req)
        } else {
            Err(error(
                ErrorKind::Unauthenticated,
                tonic::Code::Unauthenticated,
                "missing or wrong token",
            ))
        }
    }
}

/// Equality whose time does not depend on where the inputs first differ
/// (only on their lengths), so a caller cannot find the token byte by byte.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = u8::from(a.len() != b.len());
    for i in 0..a.len().max(b.len()) {
        diff |= a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0);
    }
    diff == 0
}

/// A status of `code` carrying `kind` (the single byte of its details).
pub fn error(kind: ErrorKind, code: tonic::Code, message: impl Into<String>) -> Status {
    Status::with_details(code, message, vec![kind as i32 as u8].into())
}

/// The kind a status carries, if the coordinator gave it one.
pub fn error_kind(s: &Status) -> Option<ErrorKind> {
    match s.details() {
        [b] => ErrorKind::try_from(i32::from(*b)).ok().filter(|k| *k != ErrorKind::Unspecified),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_by_content_and_length() {
        assert!(constant_time_eq(b"sesame", b"sesame"));
        assert!(!constant_time_eq(b"sesame", b"sesamf"));
        assert!(!constant_time_eq(b"sesame", b"sesam"));
        assert!(!constant_time_eq(b"", b"x"));
        let mut check = TokenCheck(Some("sesame".into()));
        let mut ok = Request::new(());
        ok.metadata_mut().insert("authorization", "Bearer sesame".parse().expect("header"));
        assert!(check.call(ok).is_ok());
        let e = check.call(Request::new(())).expect_err("no token");
        assert_eq!(
            (e.code(), error_kind(&e)),
            (tonic::Code::Unauthenticated, Some(ErrorKind::Unauthenticated))
        );
        assert!(TokenCheck(None).call(Request::new(())).is_ok(), "no token configured: open");
    }

    #[test]
    fn error_kinds_round_trip_through_a_status() {
        for k in [ErrorKind::ProtocolVersion, ErrorKind::JobOver, ErrorKind::UnknownWorker] {
            assert_eq!(error_kind(&error(k, tonic::Code::FailedPrecondition, "x")), Some(k));
        }
        assert_eq!(error_kind(&Status::unavailable("no details")), None);
    }

    /// The Rust record type the protocol carries as `TrainStats` agrees with
    /// the .proto field by field: every field set to its own tag number, then
    /// decoded by name from the compiled descriptor.
    #[test]
    fn the_stats_type_matches_the_proto_message_field_by_field() {
        use prost::Message;
        use prost_reflect::{DescriptorPool, DynamicMessage, Value};
        let pool = DescriptorPool::decode(
            &include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"))[..],
        )
        .expect("descriptor");
        let desc =
            pool.get_message_by_name("navthinker.coordinator.v1.TrainStats").expect("message");
        let mut s = pb::TrainStats::default();
        let mut ids = std::collections::BTreeMap::new();
        for f in desc.fields() {
            ids.insert(f.name().to_string(), f.number());
        }
        let n = |name: &str| f64::from(ids[name]);
        let u = |name: &str| u64::from(ids[name]);
        s.update = u("update");
        s.env_step = u("env_step");
        (s.policy, s.value, s.entropy, s.approx_kl, s.clipfrac) =
            (n("policy"), n("value"), n("entropy"), n("approx_kl"), n("clipfrac"));
        s.explained_variance = Some(n("explained_variance"));
        s.grad_norm = n("grad_norm");
        s.nonfinite_steps = Some(n("nonfinite_steps"));
        (s.aux_count, s.aux_position, s.aux_future) =
            (Some(n("aux_count")), Some(n("aux_position")), Some(n("aux_future")));
        (s.sps, s.lr, s.rollout_steps, s.recent_sr) =
            (Some(n("sps")), n("lr"), n("rollout_steps"), n("recent_sr"));
        (s.episodes, s.reward_mean, s.social_reward_mean, s.preempted) =
            (n("episodes"), n("reward_mean"), n("social_reward_mean"), Some(n("preempted")));
        (s.rollout_steps_min, s.rollout_steps_max) =
            (Some(n("rollout_steps_min")), Some(n("rollout_steps_max")));
        (s.collect_s, s.env_s, s.world_model_acting_s) =
            (n("collect_s"), n("env_s"), n("world_model_acting_s"));
        (s.policy_acting_s, s.ppo_update_s, s.wm_update_s) =
            (n("policy_acting_s"), n("ppo_update_s"), n("wm_update_s"));
        s.update_wall_s = Some(n("update_wall_s"));
        (s.wm_latent, s.wm_depth_l1, s.wm_trajectory) =
            (Some(n("wm_latent")), Some(n("wm_depth_l1")), Some(n("wm_trajectory")));
        (s.wm_presence, s.wm_reward, s.wm_grad_norm) =
            (Some(n("wm_presence")), Some(n("wm_reward")), Some(n("wm_grad_norm")));
        s.rank = Some(ids["rank"]);
        s.generation = Some(u("generation"));
        (s.world, s.reports) = (Some(ids["world"]), Some(ids["reports"]));
        s.param_hashes = vec![ids["param_hashes"].to_string()];
        s.params_identical = Some(true);
        s.timeline = Some(u("timeline"));
        let m = DynamicMessage::decode(desc.clone(), s.encode_to_vec().as_slice()).expect("decode");
        assert_eq!(m.unknown_fields().count(), 0, "every Rust field is in the .proto");
        for f in desc.fields() {
            assert!(m.has_field(&f), "`{}` is not set from the Rust type", f.name());
            let want = f64::from(f.number());
            let ok = match m.get_field(&f).as_ref() {
                Value::F64(x) => *x == want,
                Value::U64(x) => *x as f64 == want,
                Value::U32(x) => f64::from(*x) == want,
                Value::Bool(b) => *b,
                Value::List(l) => {
                    l.first().and_then(|v| v.as_str()) == Some(&f.number().to_string())
                }
                other => panic!("`{}`: unexpected {other:?}", f.name()),
            };
            assert!(ok, "`{}` (tag {}) carries another Rust field", f.name(), f.number());
        }
    }

    /// The simulator's episode record is the protocol's `EpisodeRecord`, field by field.
    #[test]
    fn the_episode_record_matches_the_proto_message() {
        use prost::Message;
        use prost_reflect::{DescriptorPool, DynamicMessage, ReflectMessage, Value};
        let pool = DescriptorPool::decode(
            &include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"))[..],
        )
        .expect("descriptor");
        let desc =
            pool.get_message_by_name("navthinker.coordinator.v1.EpisodeRecord").expect("message");
        let robot = pb::RobotRecord {
            success: true,
            spl: 2.0,
            psc: 3.0,
            h_coll: true,
            steps: 5,
            path_length: 6.0,
            geodesic: 7.0,
            scene_collisions: 8,
            min_human_distance: 9.0,
            outcome: "10".into(),
        };
        let r = pb::EpisodeRecord {
            episode_id: "1".into(),
            scene_id: "2".into(),
            humans: 3,
            robots: vec![robot],
        };
        let m = DynamicMessage::decode(desc, r.encode_to_vec().as_slice()).expect("decode");
        assert_eq!(m.get_field_by_name("episode_id").expect("id").as_str(), Some("1"));
        assert_eq!(m.get_field_by_name("scene_id").expect("scene").as_str(), Some("2"));
        assert_eq!(m.get_field_by_name("humans").expect("humans").as_u64(), Some(3));
        let robots = m.get_field_by_name("robots").expect("robots");
        let Some(Value::Message(rm)) = robots.as_list().and_then(|l| l.first()) else {
            panic!("one robot")
        };
        for f in rm.descriptor().fields() {
            let v = rm.get_field(&f);
            let want = f64::from(f.number());
            let ok = match v.as_ref() {
                Value::F32(x) => f64::from(*x) == want,
                Value::U32(x) => f64::from(*x) == want,
                Value::Bool(b) => *b,
                Value::String(t) => t == &f.number().to_string(),
                other => panic!("`{}`: unexpected {other:?}", f.name()),
            };
            assert!(
                ok,
                "RobotRecord `{}` (tag {}) carries another Rust field",
                f.name(),
                f.number()
            );
        }
        assert_eq!(rm.descriptor().fields().count(), 10);
    }

    fn pool() -> prost_reflect::DescriptorPool {
        prost_reflect::DescriptorPool::decode(
            &include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"))[..],
        )
        .expect("descriptor")
    }

    /// A message of `desc` with every field set, each to a value made from
    /// its tag (nested messages likewise, one element in each list).
    fn filled(desc: &prost_reflect::MessageDescriptor) -> prost_reflect::DynamicMessage {
        use prost_reflect::{Kind, Value};
        let mut m = prost_reflect::DynamicMessage::new(desc.clone());
        for f in desc.fields() {
            let n = f.number();
            let one = match f.kind() {
                Kind::Double => Value::F64(f64::from(n)),
                Kind::Float => Value::F32(n as f32),
                Kind::Uint64 => Value::U64(u64::from(n)),
                Kind::Uint32 => Value::U32(n),
                Kind::Bool => Value::Bool(true),
                Kind::String => Value::String(n.to_string()),
                Kind::Bytes => Value::Bytes(vec![n as u8; 3].into()),
                Kind::Message(d) => Value::Message(filled(&d)),
                other => panic!("`{}`: no test value for {other:?}", f.full_name()),
            };
            let v = if f.is_list() { Value::List(vec![one]) } else { one };
            m.set_field(&f, v);
        }
        m
    }

    /// Decoded into the Rust type and encoded again, a message of `name`
    /// with every field set comes back whole: each .proto field is a Rust
    /// field of the same tag and type.
    fn round_trips<T: prost::Message + Default>(name: &str) {
        use prost::Message;
        let desc = pool().get_message_by_name(name).expect("message");
        let m = filled(&desc);
        let back = T::decode(m.encode_to_vec().as_slice()).expect("decode into Rust");
        let again = prost_reflect::DynamicMessage::decode(desc, back.encode_to_vec().as_slice())
            .expect("decode again");
        assert_eq!(again, m, "{name} does not survive the Rust type");
    }

    #[test]
    fn the_run_files_types_are_the_protos_messages() {
        round_trips::<pb::TrainEpisode>("navthinker.coordinator.v1.TrainEpisode");
        round_trips::<pb::WorldModelEval>("navthinker.coordinator.v1.WorldModelEval");
        round_trips::<pb::WarmupMetrics>("navthinker.coordinator.v1.WarmupMetrics");
        round_trips::<pb::GenerationSync>("navthinker.coordinator.v1.GenerationSync");
        round_trips::<pb::DepthImage>("navthinker.coordinator.v1.DepthImage");
        round_trips::<pb::EpisodeRecord>("navthinker.coordinator.v1.EpisodeRecord");
        round_trips::<pb::TrainStats>("navthinker.coordinator.v1.TrainStats");
        // A oneof holds one variant at a time: each in turn.
        let desc =
            pool().get_message_by_name("navthinker.coordinator.v1.MetricsMessage").expect("m");
        for f in desc.fields() {
            let mut m = prost_reflect::DynamicMessage::new(desc.clone());
            let prost_reflect::Kind::Message(d) = f.kind() else { panic!("{}", f.name()) };
            m.set_field(&f, prost_reflect::Value::Message(filled(&d)));
            let bytes = prost::Message::encode_to_vec(&m);
            let back =
                <pb::MetricsMessage as prost::Message>::decode(bytes.as_slice()).expect("decode");
            let again = prost_reflect::DynamicMessage::decode(
                desc.clone(),
                prost::Message::encode_to_vec(&back).as_slice(),
            )
            .expect("again");
            assert_eq!(again, m, "MetricsMessage.{}", f.name());
        }
    }

    /// Records travel typed: no message of either protocol has a field of
    /// JSON text (the last two, `MetricsMessage.json` and
    /// `EpisodeResult.json`, are reserved).
    #[test]
    fn no_message_carries_json_text() {
        for m in pool().all_messages() {
            for f in m.fields() {
                let name = f.name().to_ascii_lowercase();
                assert!(
                    !(name == "json" || name.ends_with("_json")),
                    "{} is JSON text on the wire",
                    f.full_name()
                );
            }
        }
    }
}
