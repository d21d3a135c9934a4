//! One error type for the math library; each variant says what was wrong and where.
//! Nothing here names a command-line flag: the CLI adds those.

/// Errors of the math library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The scenario file could not be read.
    #[error("scenario: {0}")]
    Io(String),
    /// The scenario file could not be parsed (TOML syntax, unknown key, wrong type);
    /// `key` is the full path of the offending value (empty for a syntax error).
    #[error("{}", parse_message(key, message))]
    Parse { key: String, message: String },
    /// A scenario value is out of its domain; `key` names it (e.g. `barrier[2].radius_sq`).
    #[error("scenario key `{key}`: {message}")]
    Invalid { key: String, message: String },
    /// A barrier is not usable as configured (relative degree, u-w coupling).
    #[error("barrier `{name}`: {message}")]
    Barrier { name: String, message: String },
    /// Training the network failed.
    #[error("training: {0}")]
    Training(String),
    /// A value handed to the library (a state, `w`, a policy or disturbance name) is
    /// malformed; `what` says which.
    #[error("{what}: {message}")]
    Argument { what: String, message: String },
}

fn parse_message(key: &str, message: &str) -> String {
    if key.is_empty() {
        format!("scenario: {message}")
    } else {
        format!("scenario key `{key}`: {message}")
    }
}

impl Error {
    /// A scenario key with a bad value (also for tables that other crates read).
    pub fn invalid(key: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid {
            key: key.into(),
            message: message.into(),
        }
    }
    pub fn argument(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Argument {
            what: what.into(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
