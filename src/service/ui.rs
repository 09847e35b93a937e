//! The built-in web dashboard (issue 11): static assets embedded in the binary, served at `/` and
//! `/ui/…`, with a strict Content-Security-Policy. The page is a client of the public HTTP API
//! only (no route here reads the store), so it works offline and doubles as a reference client.
//!
//! Routes: `/` and `/ui/` (the page), `/ui/{file}` (its assets), `/favicon.ico`. They sit outside
//! `/v1/*`, so `--api-key` does not guard them; the page asks for the key and sends it as a bearer
//! token on its API calls.

use axum::extract::Path;
use axum::http::{header, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::Router;

use super::error::AppError;

/// The dashboard's policy: everything from this origin only, no inline script or style, no
/// plugins, not framable. `connect-src 'self'` covers the API calls and the event streams;
/// `img-src data: blob:` and `blob:` downloads are the result files the page builds itself.
pub const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; \
     connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// One embedded file: name under `/ui/`, content type, bytes.
struct Asset {
    name: &'static str,
    content_type: &'static str,
    body: &'static [u8],
}

const ASSETS: &[Asset] = &[
    Asset { name: "index.html", content_type: "text/html; charset=utf-8", body: include_bytes!("../../ui/index.html") },
    Asset { name: "app.js", content_type: "text/javascript; charset=utf-8", body: include_bytes!("../../ui/app.js") },
    Asset { name: "api.js", content_type: "text/javascript; charset=utf-8", body: include_bytes!("../../ui/api.js") },
    Asset { name: "charts.js", content_type: "text/javascript; charset=utf-8", body: include_bytes!("../../ui/charts.js") },
    Asset { name: "app.css", content_type: "text/css; charset=utf-8", body: include_bytes!("../../ui/app.css") },
    Asset { name: "favicon.svg", content_type: "image/svg+xml", body: include_bytes!("../../ui/favicon.svg") },
];

/// The names `/ui/{file}` serves.
pub fn asset_names() -> Vec<&'static str> {
    ASSETS.iter().map(|a| a.name).collect()
}

/// The content types of the embedded files, each once.
pub fn asset_content_types() -> Vec<&'static str> {
    let mut types: Vec<&'static str> = ASSETS.iter().map(|a| a.content_type).collect();
    types.sort_unstable();
    types.dedup();
    types
}

/// Total bytes of the embedded dashboard (the issue caps the page at 300 KB).
pub fn total_bytes() -> usize {
    ASSETS.iter().map(|a| a.body.len()).sum()
}

/// The dashboard's routes (merged into [`super::app`]).
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/", get(index))
        .route("/ui", get(|| async { Redirect::permanent("/ui/") }))
        .route("/ui/", get(index))
        .route("/ui/{file}", get(asset))
        .route("/favicon.ico", get(|| async { serve("favicon.svg") }))
}

async fn index() -> Response {
    serve("index.html")
}

async fn asset(Path(file): Path<String>) -> Response {
    serve(&file)
}

fn serve(name: &str) -> Response {
    let Some(a) = ASSETS.iter().find(|a| a.name == name) else {
        return with_security_headers(AppError::NotFound(format!("no dashboard file `{name}`")).into_response());
    };
    let cache = if a.name == "index.html" { "no-cache" } else { "public, max-age=300" };
    // Development only: `ISAC_UAV_UI_DIR=ui` serves the same files from disk, so the page can be
    // edited without a rebuild. Only the embedded names are looked up, never a client's path.
    let body: Vec<u8> = match std::env::var_os("ISAC_UAV_UI_DIR") {
        Some(dir) => std::fs::read(std::path::Path::new(&dir).join(a.name)).unwrap_or_else(|_| a.body.to_vec()),
        None => a.body.to_vec(),
    };
    let mut resp = (StatusCode::OK, body).into_response();
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(a.content_type));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    with_security_headers(resp)
}

/// CSP and the usual hardening headers on every dashboard response.
fn with_security_headers(mut resp: Response) -> Response {
    let h = resp.headers_mut();
    h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert(HeaderName::from_static("cross-origin-opener-policy"), HeaderValue::from_static("same-origin"));
    resp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_weight_under_300_kb() {
        assert!(total_bytes() < 300 * 1024, "dashboard is {} bytes", total_bytes());
    }

    #[test]
    fn no_inline_script_or_style_in_the_page() {
        let html = std::str::from_utf8(ASSETS[0].body).unwrap();
        assert!(!html.contains("<script>") && !html.contains(" style=") && !html.contains("<style"));
        assert!(!html.contains("http://") && !html.contains("https://"), "no external resources");
    }
}
