//! The web client's static files, served at `/` inside the web root only.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

/// Static files: only regular files inside the web root. A path with a segment starting
/// with `.` (dotfiles, `..`), one that resolves outside the root (a symlink out of it) or to
/// anything but a regular file (a FIFO, a device) is a 404; directories serve their
/// `index.html` under the same rule.
pub(super) async fn static_guard(
    State(root): State<std::sync::Arc<std::path::PathBuf>>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    if static_file(&root, request.uri().path()).is_some() {
        next.run(request).await
    } else {
        (StatusCode::NOT_FOUND, "not found").into_response()
    }
}

/// The regular file inside the canonical `root` that the URL path `path` names, if any
/// ([`static_guard`]).
fn static_file(root: &std::path::Path, path: &str) -> Option<std::path::PathBuf> {
    let decoded = percent_encoding::percent_decode_str(path)
        .decode_utf8()
        .ok()?;
    let mut file = root.to_path_buf();
    for segment in decoded.split('/').filter(|s| !s.is_empty()) {
        if segment.starts_with('.') || segment.contains('\\') {
            return None;
        }
        file.push(segment);
    }
    let mut real = file.canonicalize().ok()?;
    if real.is_dir() {
        real = real.join("index.html").canonicalize().ok()?;
    }
    (real.starts_with(root) && std::fs::metadata(&real).ok()?.is_file()).then_some(real)
}
