//! Reading a request: the checks made before its body (origin, token, shutdown, declared
//! length, query parameters), then the body itself, up to `max_body_bytes`: either the raw
//! audio file (parameters in the query) or `multipart/form-data` with the parts `audio`,
//! `words` or `textgrid`, and any parameter as a text part.
//!
//! The job slot (`max_jobs`, else `busy`) is taken before the body is read, so at most
//! `max_jobs` bodies (each at most `max_body_bytes`) are buffered at once; the whole body must
//! arrive within `body_timeout` (else `body_timeout`, 408).
//!
//! A refusal before the body drains the unread body first (bounded in bytes and time) unless
//! the client waits for `100 Continue`, so that the client reads the JSON error instead of a
//! connection reset.

use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::{HeaderMap, header};
use futures_util::StreamExt;
use mambatalk_protocol::Word;

use tokio::sync::OwnedSemaphorePermit;

use super::job::Jobs;
use super::params::{PARAMETERS, Params, parse_query};
use super::words::{check_word_count, parse_textgrid_part, parse_words_part};
use crate::AppState;
use crate::error::ApiError;
use crate::http::{bearer_token, check_token, origin_allowed};

/// Most bytes of an unread body drained before a refusal is sent.
const DRAIN_MAX_BYTES: u64 = 256 << 20;
/// Longest time spent draining an unread body before a refusal is sent.
const DRAIN_MAX_TIME: Duration = Duration::from_secs(10);

/// A request once its body is read and its parameters parsed.
pub(super) struct Input {
    /// The audio file, undecoded.
    pub(super) audio: Bytes,
    /// Decoder hints: file extension and/or media type.
    pub(super) hints: Vec<String>,
    /// A safe stem of the audio part's file name, for `Content-Disposition`.
    pub(super) file_stem: Option<String>,
    pub(super) params: Params,
    /// Word timings of a `words` or `textgrid` part (checked, at most `MAX_PENDING_WORDS`).
    pub(super) words: Vec<Word>,
    /// The request's headers.
    pub(super) headers: HeaderMap,
}

/// Checks a request, takes a job slot and reads its body (steps 1 and 2 of the module
/// description). The slot is returned with the request.
pub(super) async fn read_input(
    state: &AppState,
    jobs: &Jobs,
    request: Request,
) -> Result<(Input, OwnedSemaphorePermit), ApiError> {
    let (parts, body) = request.into_parts();
    let headers = parts.headers.clone();
    let expect_continue = headers
        .get(header::EXPECT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim().eq_ignore_ascii_case("100-continue"));
    // With a raw body every parameter is in the query: parse them before the body.
    let multipart = is_multipart(&headers);
    let early = early_checks(state, &headers, parts.uri.query()).and_then(|pairs| {
        let (pairs, params) = if multipart {
            (pairs, None)
        } else {
            (Vec::new(), Some(Params::parse(&pairs)?))
        };
        let permit = jobs.acquire(state.config.max_jobs)?;
        Ok((pairs, params, permit))
    });
    let (pairs, raw_params, permit) = match early {
        Ok(x) => x,
        Err(e) => {
            if !expect_continue {
                drain(body, 0).await;
            }
            return Err(e);
        }
    };
    let config = &state.config;
    let deadline = config.body_timeout;
    let bytes = tokio::time::timeout(deadline, read_limited(body, config.max_body_bytes))
        .await
        .map_err(|_| {
            ApiError::BodyTimeout(format!(
                "the request body did not arrive within {} s",
                deadline.as_secs_f64()
            ))
        })??;
    let input = match raw_params {
        None => read_multipart(Request::from_parts(parts, Body::from(bytes)), pairs).await?,
        Some(params) => {
            let hints = headers
                .get(header::CONTENT_TYPE)
                .and_then(|v| v.to_str().ok())
                .map(media_type)
                .into_iter()
                .collect();
            Input {
                audio: bytes,
                hints,
                file_stem: None,
                params,
                words: Vec::new(),
                headers,
            }
        }
    };
    Ok((input, permit))
}

/// Origin, token, shutdown, declared length and the query string; returns the query pairs.
fn early_checks(
    state: &AppState,
    headers: &HeaderMap,
    query: Option<&str>,
) -> Result<Vec<(String, String)>, ApiError> {
    let config = &state.config;
    if !origin_allowed(&config.allowed_origins, headers) {
        return Err(ApiError::ForbiddenOrigin("origin not allowed".into()));
    }
    let presented = bearer_token(headers);
    check_token(config.token.as_deref(), presented.as_deref())
        .map_err(|e| ApiError::Unauthorized(e.to_string()))?;
    if state.shutdown.is_cancelled() {
        return Err(ApiError::ShuttingDown("the server is shutting down".into()));
    }
    if let Some(len) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        && len > config.max_body_bytes as u64
    {
        return Err(body_too_large(config.max_body_bytes, Some(len)));
    }
    parse_query(query.unwrap_or(""))
}

fn body_too_large(limit: usize, len: Option<u64>) -> ApiError {
    ApiError::BodyTooLarge(match len {
        Some(len) => format!("request body of {len} bytes exceeds the limit of {limit} bytes"),
        None => format!("request body exceeds the limit of {limit} bytes"),
    })
}

/// Reads and discards a body, up to [`DRAIN_MAX_BYTES`] (after `already` bytes) and
/// [`DRAIN_MAX_TIME`].
async fn drain(body: Body, already: u64) {
    let mut stream = body.into_data_stream();
    let mut total = already;
    let _ = tokio::time::timeout(DRAIN_MAX_TIME, async {
        while let Some(Ok(chunk)) = stream.next().await {
            total += chunk.len() as u64;
            if total > DRAIN_MAX_BYTES {
                break;
            }
        }
    })
    .await;
}

/// Reads the whole body, refusing more than `limit` bytes (after draining the rest).
async fn read_limited(body: Body, limit: usize) -> Result<Bytes, ApiError> {
    let mut stream = body.into_data_stream();
    let mut buf: Vec<u8> = Vec::new();
    while let Some(chunk) = stream.next().await {
        let chunk = chunk
            .map_err(|e| ApiError::IncompleteBody(format!("the request body ended early: {e}")))?;
        if buf.len() + chunk.len() > limit {
            let read = (buf.len() + chunk.len()) as u64;
            drop(buf);
            let rest = Body::from_stream(stream);
            drain(rest, read).await;
            return Err(body_too_large(limit, None));
        }
        buf.extend_from_slice(&chunk);
    }
    Ok(Bytes::from(buf))
}

fn is_multipart(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| media_type(v) == "multipart/form-data")
}

/// The lower-case media type of a `Content-Type` value, without parameters.
fn media_type(content_type: &str) -> String {
    content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// A file stem safe for `Content-Disposition` (`[A-Za-z0-9._-]`, at most 64 characters).
pub(super) fn safe_stem(file_name: &str) -> Option<String> {
    let base = file_name.rsplit(['/', '\\']).next().unwrap_or(file_name);
    let stem = base.rsplit_once('.').map_or(base, |(s, _)| s);
    let clean: String = stem
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
        .take(64)
        .collect();
    let clean = clean.trim_start_matches('.');
    (!clean.is_empty()).then(|| clean.to_owned())
}

/// The parts of a multipart body, as read.
#[derive(Default)]
struct Parts {
    /// The audio bytes, decoder hints and file stem.
    audio: Option<(Bytes, Vec<String>, Option<String>)>,
    /// Raw `words` / `textgrid` parts: parsed once the whole body is read, so that both
    /// together are `bad_multipart` whatever their content.
    words: Option<Bytes>,
    textgrid: Option<Bytes>,
    /// Parameter parts (after the query's pairs).
    pairs: Vec<(String, String)>,
}

impl Parts {
    /// Adds one part; refuses an unknown or repeated one.
    fn add(
        &mut self,
        name: &str,
        file_name: Option<String>,
        content_type: Option<String>,
        data: Bytes,
    ) -> Result<(), ApiError> {
        let repeated = || ApiError::BadMultipart(format!("part `{name}` given more than once"));
        match name {
            "audio" => {
                if self.audio.is_some() {
                    return Err(repeated());
                }
                let mut hints = Vec::new();
                if let Some(ext) = file_name
                    .as_deref()
                    .and_then(|f| f.rsplit_once('.'))
                    .map(|(_, e)| e.to_ascii_lowercase())
                {
                    hints.push(ext);
                }
                if let Some(ct) = content_type.filter(|c| c != "application/octet-stream") {
                    hints.push(ct);
                }
                self.audio = Some((data, hints, file_name.as_deref().and_then(safe_stem)));
            }
            "words" | "textgrid" => {
                let slot = if name == "words" {
                    &mut self.words
                } else {
                    &mut self.textgrid
                };
                if slot.is_some() {
                    return Err(repeated());
                }
                *slot = Some(data);
            }
            param if PARAMETERS.contains(&param) => {
                let value = String::from_utf8(data.to_vec()).map_err(|_| {
                    ApiError::BadParameter(format!("parameter `{param}` is not UTF-8"))
                })?;
                self.pairs.push((param.to_owned(), value));
            }
            other => {
                return Err(ApiError::BadMultipart(format!(
                    "unknown part `{other}` (expected `audio`, `words`, `textgrid` or a parameter: {})",
                    PARAMETERS.join(", ")
                )));
            }
        }
        Ok(())
    }

    /// The request these parts make: parameters, audio, then words.
    fn into_input(self, headers: HeaderMap) -> Result<Input, ApiError> {
        let params = Params::parse(&self.pairs)?;
        let (audio, hints, file_stem) = self
            .audio
            .ok_or_else(|| ApiError::EmptyAudio("the multipart body has no `audio` part".into()))?;
        let words = match (self.words, self.textgrid) {
            (Some(_), Some(_)) => {
                return Err(ApiError::BadMultipart(
                    "give `words` or `textgrid`, not both".into(),
                ));
            }
            (Some(w), None) => parse_words_part(
                std::str::from_utf8(&w)
                    .map_err(|_| ApiError::BadWords("invalid `words`: not UTF-8".into()))?,
            )?,
            (None, Some(t)) => parse_textgrid_part(&t)?,
            (None, None) => Vec::new(),
        };
        check_word_count(&words)?;
        Ok(Input {
            audio,
            hints,
            file_stem,
            params,
            words,
            headers,
        })
    }
}

/// The request decoding of `POST /v1/generate` without a server: the query string, then a
/// `multipart/form-data` body (when `content_type` says so; its parts, the words and TextGrid
/// parts included) or a raw body's parameters. `Ok` when the request would go on to audio
/// decoding. This is the decoder fuzz harness's entry point (`tests/src/fuzz.rs`); the
/// server itself reads requests with the same functions.
pub async fn parse_request(query: &str, content_type: &str, body: Bytes) -> Result<(), ApiError> {
    let pairs = parse_query(query)?;
    let request = Request::builder()
        .header(header::CONTENT_TYPE, content_type)
        .body(Body::from(body))
        .map_err(|e| ApiError::BadMultipart(format!("invalid request head: {e}")))?;
    if is_multipart(request.headers()) {
        read_multipart(request, pairs).await.map(|_| ())
    } else {
        Params::parse(&pairs).map(|_| ())
    }
}

/// Reads the parts of a `multipart/form-data` body (`audio`, `words`, `textgrid`, parameters);
/// `pairs` are the query's parameters.
async fn read_multipart(request: Request, pairs: Vec<(String, String)>) -> Result<Input, ApiError> {
    let bad =
        |e: &dyn std::fmt::Display| ApiError::BadMultipart(format!("invalid multipart body: {e}"));
    let headers = request.headers().clone();
    let mut multipart = Multipart::from_request(request, &())
        .await
        .map_err(|e| bad(&e))?;
    let mut parts = Parts {
        pairs,
        ..Parts::default()
    };
    while let Some(field) = multipart.next_field().await.map_err(|e| bad(&e))? {
        let name = field.name().unwrap_or("").to_owned();
        let file_name = field.file_name().map(str::to_owned);
        let content_type = field.content_type().map(media_type);
        let data = field.bytes().await.map_err(|e| bad(&e))?;
        parts.add(&name, file_name, content_type, data)?;
    }
    parts.into_input(headers)
}
