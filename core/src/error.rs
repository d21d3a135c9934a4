//! One error type for the math library; each variant says what was wrong and where.

/// Errors of the math library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The scenario file could not be parsed (TOML syntax, unknown key, wrong type).
    #[error("scenario: {0}")]
    Parse(String),
    /// A scenario value is out of its domain; `key` names it (e.g. `barrier[2].radius_sq`).
    #[error("scenario key `{key}`: {message}")]
    Invalid { key: String, message: String },
    /// A barrier is not usable as configured (relative degree, u-w coupling).
    #[error("barrier `{name}`: {message}")]
    Barrier { name: String, message: String },
    /// Training the network failed.
    #[error("training: {0}")]
    Training(String),
    /// An argument (state, w, policy, disturbance) is malformed.
    #[error("argument `{arg}`: {message}")]
    Argument { arg: String, message: String },
}

impl Error {
    pub(crate) fn invalid(key: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid {
            key: key.into(),
            message: message.into(),
        }
    }
    pub fn argument(arg: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Argument {
            arg: arg.into(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
