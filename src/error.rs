//! The library's error type: every failure names the file (where there is one) and the problem, keeps the
//! underlying error as its [`std::error::Error::source`], and quotes at most a short excerpt of the input
//! ([`excerpt`]: control characters escaped, never raw binary).

use std::path::{Path, PathBuf};

/// The most characters of the input (or of a codec's message, which may quote the input) an error shows.
pub const MAX_QUOTE: usize = 200;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A syntax or content problem at a known line of a text file (BVH).
    #[error("{}:{line}: {msg}", path.display())]
    Parse { path: PathBuf, line: usize, msg: String },
    /// A problem with a whole file (wrong shape, missing field, unusable skeleton, ...).
    #[error("{}: {msg}", path.display())]
    File { path: PathBuf, msg: String },
    /// A file a codec (JSON, `.npy`, glTF, safetensors, GIF) refused to read or write: `what` says what was
    /// being done, `source` is the codec's error (shown shortened: decoders may quote the input).
    #[error("{}: {what}: {}", path.display(), message(source.as_ref(), MAX_QUOTE))]
    Codec { path: PathBuf, what: String, source: Box<dyn std::error::Error + Send + Sync + 'static> },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// A tensor computation (candle) failed: `context` says what was being computed (and on which file,
    /// where there is one).
    #[error("{context}: {}", message(source, 4 * MAX_QUOTE))]
    Compute { context: String, source: candle_core::Error },
    /// A problem not tied to one file (bad arguments, inconsistent options).
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn file(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::File { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), source }
    }
    pub fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
    /// A codec's error on `path` (`what`: e.g. "invalid recipe", "not a valid glTF/GLB file").
    pub fn codec(path: impl AsRef<Path>, what: impl Into<String>, source: impl Into<Box<dyn std::error::Error + Send + Sync + 'static>>) -> Self {
        let source: Box<dyn std::error::Error + Send + Sync + 'static> = match source.into().downcast::<candle_core::Error>() {
            Ok(c) => Box::new(without_backtrace(*c)),
            Err(other) => other,
        };
        Error::Codec { path: path.as_ref().to_path_buf(), what: what.into(), source }
    }
    /// A candle error while computing `context`.
    pub fn compute(context: impl Into<String>, source: candle_core::Error) -> Self {
        Error::Compute { context: context.into(), source: without_backtrace(source) }
    }
    /// Attach a file name to an error that has none yet.
    pub fn in_file(self, path: impl AsRef<Path>) -> Self {
        match self {
            Error::Invalid(msg) => Error::file(path, msg),
            Error::Compute { context, source } => Error::Compute { context: format!("{}: {context}", path.as_ref().display()), source },
            e => e,
        }
    }
}

/// A candle error without the backtrace candle attaches when `RUST_BACKTRACE` is set (its message would
/// print the whole stack).
pub fn without_backtrace(e: candle_core::Error) -> candle_core::Error {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => without_backtrace(*inner),
        candle_core::Error::Context { inner, context } => candle_core::Error::Context { inner: Box::new(without_backtrace(*inner)), context },
        candle_core::Error::WithPath { inner, path } => candle_core::Error::WithPath { inner: Box::new(without_backtrace(*inner)), path },
        e => e,
    }
}

/// A foreign error's message for ours: cut before a backtrace, then [`excerpt`].
fn message(e: &dyn std::error::Error, max: usize) -> String {
    let s = e.to_string();
    let cut = ["\nstack backtrace:", "\n   0: "].iter().filter_map(|m| s.find(m)).min().unwrap_or(s.len());
    excerpt(s[..cut].trim_end(), max)
}

/// At most `max` characters of `s`, control characters escaped (`\n`, `\u{0}`), `...` where it was cut:
/// what an error message may quote of the input.
pub fn excerpt(s: &str, max: usize) -> String {
    let mut out = String::new();
    for (n, c) in s.chars().enumerate() {
        if n >= max {
            out.push_str("...");
            break;
        }
        if c == '\u{fffd}' {
            out.push_str("\\u{fffd}");
        } else if c.is_control() {
            out.extend(c.escape_debug());
        } else {
            out.push(c);
        }
    }
    out
}

/// Reject a numeric option that is not a positive integer (`name`: the option as the user knows it,
/// e.g. `--batch-size`), or that is above `max`.
pub fn check_count(name: &str, value: u64, max: u64) -> Result<()> {
    if value == 0 {
        return Err(Error::invalid(format!("{name} must be at least 1, not 0")));
    }
    if value > max {
        return Err(Error::invalid(format!("{name} {value} is absurdly large (at most {max})")));
    }
    Ok(())
}

/// Reject a real-valued option that is not a finite number in `[min, max]` (`min_open`: `min` itself is
/// excluded, e.g. a frame rate must be above 0).
pub fn check_real(name: &str, value: f64, min: f64, min_open: bool, max: f64) -> Result<()> {
    let low_ok = if min_open { value > min } else { value >= min };
    if !value.is_finite() || !low_ok || value > max {
        let range = format!("{}{min}, {max}]", if min_open { "(" } else { "[" });
        return Err(Error::invalid(format!("{name} must be a finite number in {range}, not {value}")));
    }
    Ok(())
}
