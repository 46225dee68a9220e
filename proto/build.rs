//! Compiles the coordinator and policy protocols with protox (pure Rust, no protoc).

/// Messages of the coordinator protocol that are the run files' own types
/// (`navthinker_runfiles`, prost derives): a rank's stats, the episode
/// records and the metrics messages reach `metrics.mcap` and the
/// evaluation files as they were made, with no conversion.
const RUNFILES_TYPES: [&str; 11] = [
    "TrainStats",
    "EpisodeRecord",
    "RobotRecord",
    "MetricsMessage",
    "TrainEpisode",
    "WorldModelEval",
    "WorldEval",
    "WarmupMetrics",
    "GenerationSync",
    "DepthImage",
    "Timestamp",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos =
        ["navthinker/coordinator/v1/coordinator.proto", "navthinker/policy/v1/policy.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["."])?;
    // The descriptor, for the tests that check the Rust types against the .proto.
    let descriptor = std::path::Path::new(&std::env::var("OUT_DIR")?).join("descriptor.bin");
    std::fs::write(&descriptor, prost::Message::encode_to_vec(&fds))?;
    let mut config = tonic_prost_build::configure().build_server(true).build_client(true);
    for m in RUNFILES_TYPES {
        config = config.extern_path(
            format!(".navthinker.coordinator.v1.{m}"),
            format!("::navthinker_runfiles::{m}"),
        );
    }
    config.compile_fds(fds)?;
    Ok(())
}
