use std::path::PathBuf;

/// Errors of the simulator's input paths. Each names what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// A scene family name that is not one of `hm3d-like`, `mp3d-like`.
    #[error("unknown scene family `{0}` (expected `hm3d-like` or `mp3d-like`)")]
    UnknownFamily(String),
    /// A split name that is not `train`, `val` or `test`.
    #[error("unknown split `{0}` (expected `train`, `val` or `test`)")]
    UnknownSplit(String),
    /// A scene id that is not `family/split/index`.
    #[error("bad scene id `{0}` (expected `family/split/index`, e.g. `hm3d-like/val/7`)")]
    BadSceneId(String),
    /// A configuration value out of its range.
    #[error("config field `{field}`: {message}")]
    Config { field: String, message: String },
    /// A malformed episode file; `field` is a JSON path such as `episodes[3].start_position`.
    #[error("episode file {}: {field}: {message}", path.display())]
    Episode { path: PathBuf, field: String, message: String },
    /// A pose or point that is outside the map or not navigable.
    #[error("{what} ({x:.3}, {y:.3}) is {problem}")]
    BadPose { what: String, x: f32, y: f32, problem: String },
    /// A mesh, map or scene file that cannot be used; says what is wrong with it.
    #[error("{}: {message}", path.display())]
    Mesh { path: PathBuf, message: String },
    /// A mesh without a walkable level at the height asked for (an episode's start).
    #[error("{}: no walkable level at height {height:.2} m (levels at {levels})", path.display())]
    NoLevel { path: PathBuf, height: f32, levels: String },
    /// A file that could not be written (names the file).
    #[error(transparent)]
    Write(#[from] navthinker_runfiles::RunsError),
    /// An I/O error on a named file.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl EnvError {
    pub fn config(field: impl Into<String>, message: impl Into<String>) -> EnvError {
        EnvError::Config { field: field.into(), message: message.into() }
    }
    pub fn mesh(path: impl Into<PathBuf>, message: impl Into<String>) -> EnvError {
        EnvError::Mesh { path: path.into(), message: message.into() }
    }
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> EnvError {
        EnvError::Io { path: path.into(), source }
    }
}
