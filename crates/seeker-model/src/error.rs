use seeker_data::DataError;
use seeker_vision::VisionError;

/// Errors of training, checkpoints and extraction. Each names the file and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum SeekerError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Vision(#[from] VisionError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Image(#[from] seeker_data::image::ImageError),
    #[error(transparent)]
    Roi(#[from] crate::roi::RoiError),
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("{0}")]
    Invalid(String),
}

impl SeekerError {
    pub fn file(path: impl AsRef<std::path::Path>, message: impl Into<String>) -> Self {
        SeekerError::File {
            path: path.as_ref().display().to_string(),
            message: message.into(),
        }
    }
}

/// A config that cannot be used, with the file it came from.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct ConfigError {
    pub path: String,
    pub message: String,
}

pub type Result<T> = std::result::Result<T, SeekerError>;

/// Reads an experiment file: TOML into `T`, then `validate`; every failure names the file.
pub fn load_toml<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    validate: impl Fn(&T) -> std::result::Result<(), String>,
) -> std::result::Result<T, ConfigError> {
    let err = |message: String| ConfigError {
        path: path.display().to_string(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let cfg: T = toml::from_str(&text).map_err(|e| err(toml_message(&text, &e)))?;
    validate(&cfg).map_err(err)?;
    Ok(cfg)
}

/// A TOML error on one line: `line L, column C: message` (toml's own display quotes the
/// offending line over several).
pub fn toml_message(text: &str, e: &toml::de::Error) -> String {
    let message = e.message().split_whitespace().collect::<Vec<_>>().join(" ");
    match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
            format!("line {line}, column {column}: {message}")
        }
        None => message,
    }
}

/// An experiment as TOML, every default written out (what a run folder records in
/// `run_dir/config.toml`).
pub fn to_toml<T: serde::Serialize>(
    cfg: &T,
    run_dir: &std::path::Path,
) -> std::result::Result<String, ConfigError> {
    toml::to_string_pretty(cfg).map_err(|e| ConfigError {
        path: run_dir.join("config.toml").display().to_string(),
        message: format!("cannot write the config as TOML: {e}"),
    })
}

/// A tensor's values read back to the host, `[∏ dims]` row-major.
pub fn tensor_vec<const D: usize>(t: burn::prelude::Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| SeekerError::Invalid(format!("tensor read-back: {e:?}")))
}
