//! Typed errors of the library.
//!
//! Every error that can come from user input names the file (or key) and the cause, so the CLI
//! can print it as one line. Panics are reserved for broken invariants inside the crate.

use std::path::{Path, PathBuf};

/// The library's error type.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Its message includes the I/O error's, which is therefore not also its `source()`: a
    /// cause chain would print it twice.
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    /// A data file exists but its content is not what its format says.
    #[error("{}: {message}", path.display())]
    Format { path: PathBuf, message: String },
    /// A configuration or protocol file is invalid.
    #[error("{}: {message}", path.display())]
    Config { path: PathBuf, message: String },
    /// An argument or combination of arguments that cannot work.
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl AsRef<Path>, cause: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            cause,
        }
    }

    pub fn format(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    /// A CSV reader's error: I/O stays I/O, the rest (ragged rows, bad UTF-8) is a format error.
    pub fn csv(path: impl AsRef<Path>, e: csv::Error) -> Self {
        let message = e.to_string();
        match e.into_kind() {
            csv::ErrorKind::Io(io) => Error::io(path, io),
            _ => Error::format(path, message),
        }
    }

    pub fn config(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Config {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }
}

/// Attaches a path to `std::io::Result`s.
pub trait IoContext<T> {
    fn at(self, path: impl AsRef<Path>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: impl AsRef<Path>) -> Result<T> {
        self.map_err(|e| Error::io(path, e))
    }
}
