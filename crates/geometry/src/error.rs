//! One error-code table for the whole project.
//!
//! Every failure that reaches a user (CLI exit message or HTTP body) is an [`Error`] carrying one
//! [`ErrorCode`]. The table below is the single place that decides the stable snake_case code,
//! the HTTP status and the CLI exit code of each kind of failure.

use serde_json::{Map, Value};
use std::fmt;

macro_rules! error_table {
    ($( $variant:ident => ($code:literal, $status:literal, $exit:literal, $doc:literal) ),+ $(,)?) => {
        /// Stable, documented error codes. Never renumber or rename: clients match on them.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum ErrorCode { $( #[doc = $doc] $variant ),+ }

        impl ErrorCode {
            /// All codes, in table order (used by docs and tests).
            pub const ALL: &'static [ErrorCode] = &[$(ErrorCode::$variant),+];
            /// The snake_case code clients match on.
            pub fn as_str(self) -> &'static str { match self { $(ErrorCode::$variant => $code),+ } }
            /// HTTP status the server answers with.
            pub fn http_status(self) -> u16 { match self { $(ErrorCode::$variant => $status),+ } }
            /// Process exit code the CLI ends with.
            pub fn exit_code(self) -> i32 { match self { $(ErrorCode::$variant => $exit),+ } }
            /// The code of a snake_case name (jobs read back from a shared store).
            pub fn parse(name: &str) -> Option<ErrorCode> {
                match name { $($code => Some(ErrorCode::$variant),)+ _ => None }
            }
            /// One-line description of the code.
            pub fn description(self) -> &'static str { match self { $(ErrorCode::$variant => $doc),+ } }
        }
    };
}

error_table! {
    InvalidPointCloud => ("invalid_point_cloud", 400, 3, "The point cloud could not be parsed or holds no usable points."),
    InvalidArgument   => ("invalid_argument", 400, 2, "A command-line argument or request field has an unusable value."),
    Unauthorized      => ("unauthorized", 401, 2, "A bearer token is required and was missing or wrong."),
    NotFound          => ("not_found", 404, 4, "The file, job or route does not exist."),
    MethodNotAllowed  => ("method_not_allowed", 405, 2, "The route exists but not for this HTTP method."),
    RequestTimeout    => ("request_timeout", 408, 5, "The upload did not arrive within the configured time."),
    Expired           => ("expired", 410, 4, "The job existed but its result was evicted."),
    PayloadTooLarge   => ("payload_too_large", 413, 3, "The upload or the cloud exceeds a configured size or point limit."),
    UnsupportedFormat => ("unsupported_format", 415, 3, "The file format or content type is not one gpcr reads."),
    ValidationFailed  => ("validation_failed", 422, 2, "The request was well-formed but its settings are inconsistent."),
    QueueFull         => ("queue_full", 503, 5, "The job queue, or the memory for parsing uploads, is full; retry after the advertised delay."),
    ModelUnavailable  => ("model_unavailable", 503, 5, "A model needed for this request is not configured or failed to load."),
    ShuttingDown      => ("shutting_down", 503, 5, "The server is shutting down and takes no new work."),
    StoreUnavailable  => ("store_unavailable", 503, 5, "The shared job store (Redis) cannot be reached; retry shortly."),
    WorkerLost        => ("worker_lost", 500, 7, "The workers that took the job stopped answering, as many times as store.max_attempts allows."),
    Canceled          => ("canceled", 409, 6, "The job was canceled."),
    NotReady          => ("not_ready", 409, 6, "The job has not succeeded (yet), so it has no such product."),
    Io                => ("io_error", 500, 7, "Reading or writing a file failed."),
    Internal          => ("internal", 500, 1, "An unexpected internal failure (a bug): please report it."),
}

/// A user-facing error: code, message and structured details (file, field, offset, value...).
#[derive(Debug, Clone)]
pub struct Error {
    pub code: ErrorCode,
    pub message: String,
    pub details: Map<String, Value>,
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Error { code, message: message.into(), details: Map::new() }
    }

    /// Attach one structured detail (builder style).
    pub fn with(mut self, key: &str, value: impl Into<Value>) -> Self {
        self.details.insert(key.to_string(), value.into());
        self
    }

    pub fn invalid_cloud(file: &str, message: impl Into<String>) -> Self {
        Error::new(ErrorCode::InvalidPointCloud, format!("{file}: {}", message.into())).with("file", file)
    }

    pub fn invalid_argument(field: &str, value: impl fmt::Display, why: impl fmt::Display) -> Self {
        let value = value.to_string();
        Error::new(ErrorCode::InvalidArgument, format!("{field} = {value:?}: {why}"))
            .with("field", field)
            .with("value", value)
    }

    /// `Ok` when `value` lies in `[lo, hi]` (NaN never does), else the `invalid_argument` that
    /// names the field and its range.
    pub fn check_range<T: PartialOrd + fmt::Display>(field: &str, value: T, lo: T, hi: T) -> Result<()> {
        if value >= lo && value <= hi {
            Ok(())
        } else {
            Err(Error::invalid_argument(field, &value, format!("must be in [{lo}, {hi}]")))
        }
    }

    /// `Ok` when `0 < value <= hi` (NaN never is), else the `invalid_argument` naming the range.
    pub fn check_positive<T: PartialOrd + fmt::Display + Default>(
        field: &str,
        value: T,
        hi: T,
    ) -> Result<()> {
        if value > T::default() && value <= hi {
            Ok(())
        } else {
            Err(Error::invalid_argument(field, &value, format!("must be in (0, {hi}]")))
        }
    }

    pub fn io(path: &std::path::Path, err: &std::io::Error) -> Self {
        let code =
            if err.kind() == std::io::ErrorKind::NotFound { ErrorCode::NotFound } else { ErrorCode::Io };
        let shown = path.display().to_string();
        Error::new(code, format!("{shown}: {err}")).with("file", shown)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Error::new(ErrorCode::Internal, message)
    }

    /// The JSON body `{"error": {"code", "message", "details"}}` used by the server and `--format json`.
    pub fn to_json(&self) -> Value {
        serde_json::json!({
            "error": {
                "code": self.code.as_str(),
                "message": self.message,
                "details": Value::Object(self.details.clone()),
            }
        })
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({})", self.message, self.code.as_str())
    }
}

impl std::error::Error for Error {}

/// As `{"code", "message", "details"}`: how a job's error is kept in a shared store.
impl serde::Serialize for Error {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let mut st = s.serialize_struct("Error", 3)?;
        st.serialize_field("code", self.code.as_str())?;
        st.serialize_field("message", &self.message)?;
        st.serialize_field("details", &self.details)?;
        st.end()
    }
}

impl<'de> serde::Deserialize<'de> for Error {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(serde::Deserialize)]
        struct Raw {
            code: String,
            message: String,
            #[serde(default)]
            details: Map<String, Value>,
        }
        let r = Raw::deserialize(d)?;
        let code = ErrorCode::parse(&r.code)
            .ok_or_else(|| serde::de::Error::custom(format!("unknown error code {:?}", r.code)))?;
        Ok(Error { code, message: r.message, details: r.details })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_unique_snake_case() {
        let mut seen = std::collections::HashSet::new();
        for c in ErrorCode::ALL {
            assert!(seen.insert(c.as_str()), "duplicate code {}", c.as_str());
            assert!(c.as_str().chars().all(|ch| ch.is_ascii_lowercase() || ch == '_'));
            assert!((400..600).contains(&c.http_status()));
        }
    }

    #[test]
    fn errors_round_trip_through_serde() {
        for c in ErrorCode::ALL {
            assert_eq!(ErrorCode::parse(c.as_str()), Some(*c));
        }
        let e = Error::new(ErrorCode::WorkerLost, "gone").with("attempts", 2);
        let back: Error = serde_json::from_str(&serde_json::to_string(&e).unwrap()).unwrap();
        assert_eq!((back.code, back.message, back.details), (e.code, e.message, e.details));
    }

    #[test]
    fn json_body_has_code_message_details() {
        let e = Error::invalid_cloud("a.ply", "truncated").with("offset", 12);
        let v = e.to_json();
        assert_eq!(v["error"]["code"], "invalid_point_cloud");
        assert_eq!(v["error"]["details"]["offset"], 12);
        assert_eq!(v["error"]["details"]["file"], "a.ply");
    }
}
