//! Why a job's settings or world could not be had.

/// Why settings or a world could not be had. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The settings file cannot be read.
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The settings file is not valid settings.
    #[error("{}: {source}", path.display())]
    Settings {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong, where.
        source: toml::de::Error,
    },
    /// The map and tasks make no world.
    #[error(transparent)]
    World(#[from] world::WorldError),
    /// A sub-task cannot be encoded as the settings ask.
    #[error("{0}")]
    Encoding(String),
}
