//! Request checks shared by the websocket and HTTP endpoints: the `Origin` allow-list and the
//! bearer token.

use axum::http::{HeaderMap, header};

/// Whether the request's `Origin` passes the allow-list (an empty list, or no `Origin` header:
/// allowed; `*` in the list allows any origin).
pub fn origin_allowed(allowed: &[String], headers: &HeaderMap) -> bool {
    if allowed.is_empty() {
        return true;
    }
    match headers.get(header::ORIGIN) {
        None => true,
        Some(o) => o
            .to_str()
            .is_ok_and(|o| allowed.iter().any(|a| a == o || a == "*")),
    }
}

/// The token of an `Authorization` header; a header that is not `Bearer <token>` yields an
/// empty (never valid) token.
pub fn bearer_token(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::AUTHORIZATION)?;
    let text = value.to_str().unwrap_or("");
    let token = text
        .strip_prefix("Bearer ")
        .or_else(|| text.strip_prefix("bearer "))
        .unwrap_or("");
    Some(token.trim().to_owned())
}

/// Why a request's token was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TokenError {
    /// The server requires a token and none was presented.
    #[error("missing token")]
    Missing,
    /// The presented token is not the server's.
    #[error("invalid token")]
    Invalid,
}

/// Checks a presented token against the server's (`None`: no token required).
pub fn check_token(expected: Option<&str>, presented: Option<&str>) -> Result<(), TokenError> {
    let Some(expected) = expected else {
        return Ok(());
    };
    match presented {
        None => Err(TokenError::Missing),
        Some(t) if constant_time_eq(t.as_bytes(), expected.as_bytes()) => Ok(()),
        Some(_) => Err(TokenError::Invalid),
    }
}

/// Byte equality whose time does not depend on where the inputs differ.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    #[test]
    fn tokens() {
        assert_eq!(check_token(None, None), Ok(()));
        assert_eq!(check_token(Some("s3cret"), None), Err(TokenError::Missing));
        assert_eq!(
            check_token(Some("s3cret"), Some("nope")),
            Err(TokenError::Invalid)
        );
        assert_eq!(
            check_token(Some("s3cret"), Some("")),
            Err(TokenError::Invalid)
        );
        assert_eq!(check_token(Some("s3cret"), Some("s3cret")), Ok(()));
        let mut h = HeaderMap::new();
        assert_eq!(bearer_token(&h), None);
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer s3cret"),
        );
        assert_eq!(bearer_token(&h).as_deref(), Some("s3cret"));
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Basic abc"));
        assert_eq!(bearer_token(&h).as_deref(), Some(""));
    }

    #[test]
    fn origins() {
        let mut h = HeaderMap::new();
        let allowed = vec!["https://a.example".to_owned()];
        assert!(origin_allowed(&[], &h));
        assert!(origin_allowed(&allowed, &h));
        h.insert(
            header::ORIGIN,
            HeaderValue::from_static("https://b.example"),
        );
        assert!(!origin_allowed(&allowed, &h));
        assert!(origin_allowed(&["*".to_owned()], &h));
        h.insert(
            header::ORIGIN,
            HeaderValue::from_static("https://a.example"),
        );
        assert!(origin_allowed(&allowed, &h));
    }
}
