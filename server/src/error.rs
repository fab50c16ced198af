//! The server's errors: [`ServerError`] (start-up and infrastructure), [`SessionError`] (what
//! ends a websocket session: an `error` message, `status` and a close code) and [`ApiError`]
//! (the refusal or failure of an HTTP request, with its JSON response).

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use mambatalk_protocol::ErrorCode;
use serde_json::json;
use thiserror::Error;

/// What can go wrong while starting or running the server (not per-session protocol errors:
/// those are `error` messages on the session's socket).
#[derive(Debug, Error)]
pub enum ServerError {
    /// The model could not be loaded or built.
    #[error("model: {0}")]
    Model(#[from] mambatalk_model::ModelError),
    /// A model config file could not be read or parsed.
    #[error("model config {path}: {reason}")]
    ModelConfig {
        /// The config file.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// An I/O error (binding, serving).
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    /// The resampler could not be built for a rate.
    #[error("resampler: {0}")]
    Resampler(String),
    /// An inference worker could not be started or is gone.
    #[error("inference worker: {0}")]
    Worker(String),
    /// Anything else that should not happen.
    #[error("internal: {0}")]
    Internal(String),
}

/// A fatal session error: sent as `error` + `status` and closed with the code's close code
/// (PROTOCOL §9), unless the socket itself failed.
#[derive(Debug, Error)]
#[error("{code:?}: {message}")]
pub struct SessionError {
    /// The protocol error code.
    pub code: ErrorCode,
    /// The human-readable message of the `error` message.
    pub message: String,
    /// The socket itself failed: nothing more can be sent (the session may be resumed).
    pub gone: bool,
}

impl SessionError {
    /// An error with `code` and `message` on a socket that still works.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        SessionError {
            code,
            message: message.into(),
            gone: false,
        }
    }
}

impl From<mambatalk_protocol::ProtocolError> for SessionError {
    fn from(e: mambatalk_protocol::ProtocolError) -> Self {
        SessionError::new(e.code(), e.to_string())
    }
}

impl From<ServerError> for SessionError {
    fn from(e: ServerError) -> Self {
        SessionError::new(ErrorCode::Internal, e.to_string())
    }
}

/// A refusal or failure of a request: an HTTP status and a JSON body
/// `{"error":{"code":..,"message":..}}`.
#[derive(Debug, Error)]
pub enum ApiError {
    /// An unknown, repeated or invalid parameter (400 `bad_parameter`).
    #[error("{0}")]
    BadParameter(String),
    /// A body that is not valid `multipart/form-data`, or an unknown or repeated part (400 `bad_multipart`).
    #[error("{0}")]
    BadMultipart(String),
    /// A `words` part that does not parse or has invalid timings (400 `bad_words`).
    #[error("{0}")]
    BadWords(String),
    /// A `textgrid` part that does not parse or has no words tier (400 `bad_textgrid`).
    #[error("{0}")]
    BadTextGrid(String),
    /// `model` names a model this server does not serve (400 `unknown_model`).
    #[error("{0}")]
    UnknownModel(String),
    /// No audio, or a file without samples (400 `empty_audio`).
    #[error("{0}")]
    EmptyAudio(String),
    /// NaN or infinite samples in a float file (400 `non_finite_audio`).
    #[error("{0}")]
    NonFiniteAudio(String),
    /// Missing or wrong bearer token (401 `unauthorized`).
    #[error("{0}")]
    Unauthorized(String),
    /// `Origin` not in the allow-list (403 `forbidden_origin`).
    #[error("{0}")]
    ForbiddenOrigin(String),
    /// Body larger than `max_body_bytes` (413 `body_too_large`).
    #[error("{0}")]
    BodyTooLarge(String),
    /// The body did not arrive within `body_timeout` (408 `body_timeout`).
    #[error("{0}")]
    BodyTimeout(String),
    /// The connection ended, or failed, before the declared body had arrived (400
    /// `incomplete_body`).
    #[error("{0}")]
    IncompleteBody(String),
    /// Audio longer than `max_audio_seconds` (413 `audio_too_long`).
    #[error("{0}")]
    AudioTooLong(String),
    /// Not a decodable WAV, FLAC, MP3 or OGG/Vorbis file, or an unsupported rate (415 `unsupported_media`).
    #[error("{0}")]
    UnsupportedMedia(String),
    /// Every job slot is taken (429 `busy`).
    #[error("{0}")]
    Busy(String),
    /// The server is shutting down (503 `shutting_down`).
    #[error("{0}")]
    ShuttingDown(String),
    /// A websocket upgrade beyond the connection cap (503 `too_many_connections`).
    #[error("{0}")]
    TooManyConnections(String),
    /// A server-side failure (500 `internal`).
    #[error("{0}")]
    Internal(String),
    /// A method other than POST (405 `method_not_allowed`, `Allow: POST`).
    #[error("{0}")]
    MethodNotAllowed(String),
}

impl ApiError {
    /// Every code [`Self::code`] returns (the metrics start a series for each).
    pub const CODES: [&'static str; 19] = [
        "bad_parameter",
        "bad_multipart",
        "bad_words",
        "bad_textgrid",
        "unknown_model",
        "empty_audio",
        "non_finite_audio",
        "unauthorized",
        "forbidden_origin",
        "body_too_large",
        "body_timeout",
        "incomplete_body",
        "audio_too_long",
        "unsupported_media",
        "busy",
        "shutting_down",
        "too_many_connections",
        "internal",
        "method_not_allowed",
    ];

    /// The error code of the JSON body (and of the metrics).
    pub fn code(&self) -> &'static str {
        match self {
            ApiError::BadParameter(_) => "bad_parameter",
            ApiError::BadMultipart(_) => "bad_multipart",
            ApiError::BadWords(_) => "bad_words",
            ApiError::BadTextGrid(_) => "bad_textgrid",
            ApiError::UnknownModel(_) => "unknown_model",
            ApiError::EmptyAudio(_) => "empty_audio",
            ApiError::NonFiniteAudio(_) => "non_finite_audio",
            ApiError::Unauthorized(_) => "unauthorized",
            ApiError::ForbiddenOrigin(_) => "forbidden_origin",
            ApiError::BodyTooLarge(_) => "body_too_large",
            ApiError::BodyTimeout(_) => "body_timeout",
            ApiError::IncompleteBody(_) => "incomplete_body",
            ApiError::AudioTooLong(_) => "audio_too_long",
            ApiError::UnsupportedMedia(_) => "unsupported_media",
            ApiError::Busy(_) => "busy",
            ApiError::ShuttingDown(_) => "shutting_down",
            ApiError::TooManyConnections(_) => "too_many_connections",
            ApiError::Internal(_) => "internal",
            ApiError::MethodNotAllowed(_) => "method_not_allowed",
        }
    }

    /// The HTTP status.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadParameter(_)
            | ApiError::IncompleteBody(_)
            | ApiError::BadMultipart(_)
            | ApiError::BadWords(_)
            | ApiError::BadTextGrid(_)
            | ApiError::UnknownModel(_)
            | ApiError::EmptyAudio(_)
            | ApiError::NonFiniteAudio(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            ApiError::ForbiddenOrigin(_) => StatusCode::FORBIDDEN,
            ApiError::BodyTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::BodyTooLarge(_) | ApiError::AudioTooLong(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMedia(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Busy(_) => StatusCode::TOO_MANY_REQUESTS,
            ApiError::ShuttingDown(_) | ApiError::TooManyConnections(_) => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            ApiError::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
        }
    }

    /// The JSON error object `{"error":{"code":..,"message":..}}`.
    pub fn to_json(&self) -> serde_json::Value {
        json!({"error": {"code": self.code(), "message": self.to_string()}})
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut response = (self.status(), axum::Json(self.to_json())).into_response();
        let headers = response.headers_mut();
        match self {
            ApiError::Unauthorized(_) => {
                headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            ApiError::Busy(_) | ApiError::ShuttingDown(_) | ApiError::TooManyConnections(_) => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
            }
            ApiError::BodyTooLarge(_) | ApiError::BodyTimeout(_) => {
                headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
            }
            ApiError::MethodNotAllowed(_) => {
                headers.insert(header::ALLOW, HeaderValue::from_static("POST"));
            }
            _ => {}
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::ApiError;

    /// One value of every variant. The match below has no wildcard: a new variant does not
    /// compile until it is listed here, and the test then checks `CODES` has its code.
    fn every() -> Vec<ApiError> {
        let m = String::new;
        let all = vec![
            ApiError::BadParameter(m()),
            ApiError::BadMultipart(m()),
            ApiError::BadWords(m()),
            ApiError::BadTextGrid(m()),
            ApiError::UnknownModel(m()),
            ApiError::EmptyAudio(m()),
            ApiError::NonFiniteAudio(m()),
            ApiError::Unauthorized(m()),
            ApiError::ForbiddenOrigin(m()),
            ApiError::BodyTooLarge(m()),
            ApiError::BodyTimeout(m()),
            ApiError::IncompleteBody(m()),
            ApiError::AudioTooLong(m()),
            ApiError::UnsupportedMedia(m()),
            ApiError::Busy(m()),
            ApiError::ShuttingDown(m()),
            ApiError::TooManyConnections(m()),
            ApiError::Internal(m()),
            ApiError::MethodNotAllowed(m()),
        ];
        for e in &all {
            match e {
                ApiError::BadParameter(_)
                | ApiError::BadMultipart(_)
                | ApiError::BadWords(_)
                | ApiError::BadTextGrid(_)
                | ApiError::UnknownModel(_)
                | ApiError::EmptyAudio(_)
                | ApiError::NonFiniteAudio(_)
                | ApiError::Unauthorized(_)
                | ApiError::ForbiddenOrigin(_)
                | ApiError::BodyTooLarge(_)
                | ApiError::BodyTimeout(_)
                | ApiError::IncompleteBody(_)
                | ApiError::AudioTooLong(_)
                | ApiError::UnsupportedMedia(_)
                | ApiError::Busy(_)
                | ApiError::ShuttingDown(_)
                | ApiError::TooManyConnections(_)
                | ApiError::Internal(_)
                | ApiError::MethodNotAllowed(_) => {}
            }
        }
        all
    }

    #[test]
    fn codes_lists_every_variant_once() {
        let codes: Vec<&str> = every().iter().map(ApiError::code).collect();
        assert_eq!(codes, ApiError::CODES);
    }
}
