//! Bearer-key authentication and tenants (`--api-key`, `--api-keys-file`).
//!
//! Every request to `/v1/*` is made by a [`Caller`]: a tenant, and whether it is an operator
//! (`admin`). Jobs, sweeps, listings, events and idempotency keys belong to the tenant that
//! created them; another tenant's job or sweep is a 404, never a 403, so ids leak nothing.
//!
//! * No key configured: every request is the tenant `default` ([`DEFAULT_TENANT`]).
//! * `--api-key KEY`: the one key is the tenant `default` (what every job stored before tenants
//!   belongs to).
//! * `--api-keys-file PATH`: one key per line, `name: hash` or `name: hash admin`, where `hash` is
//!   an Argon2 PHC string (`isac-uav hash-key` prints such a line) and `admin` gives the key the
//!   operator's scope: it sees and cancels every tenant's jobs and sweeps, and reads `/metrics`
//!   under `--metrics-require-key`. Blank lines and `#` comments are skipped; several lines may
//!   name one tenant (key rotation). A malformed file is refused with its line number. The file
//!   is read again on SIGHUP; a file that does not parse then keeps the keys in force.
//!
//! A missing or wrong key is a 401 problem with `WWW-Authenticate: Bearer`; two `Authorization`
//! headers are a 400. Keys never reach the logs, and a key is compared in constant time: the one
//! `--api-key` with [`key_matches`], hashes by Argon2's own constant-time check. A key verified
//! once is remembered by its SHA-256 (the hash costs tens of milliseconds, by design) until the
//! keys change; wrong keys are remembered too, a bounded number, and the hash runs for one
//! request at a time, so a flood of wrong keys costs one core at most.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use super::error::AppError;
use super::repo::{idempotency_scope, DEFAULT_TENANT};
use super::state::AppState;

/// Who makes a request: its tenant, whether it is an operator, and the scope of its
/// idempotency keys.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub tenant: String,
    /// An operator's key (`admin` in the keys file): every tenant's jobs and sweeps.
    pub admin: bool,
    /// Where its `Idempotency-Key`s live ([`super::repo::IdempotencyKey::scope`]).
    pub scope: String,
    /// The tenant came from the keys file (it is counted on `/metrics`).
    pub named: bool,
}

impl Caller {
    /// The caller of a server without keys.
    pub fn anonymous() -> Caller {
        Caller { tenant: DEFAULT_TENANT.to_string(), admin: false, scope: idempotency_scope(None), named: false }
    }

    /// Whether this caller may see what `tenant` owns.
    pub fn sees(&self, tenant: &str) -> bool {
        self.admin || self.tenant == tenant
    }

    /// The tenant filter of this caller's listings (None: every tenant's).
    pub fn filter(&self) -> Option<String> {
        (!self.admin).then(|| self.tenant.clone())
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Self::Rejection> {
        Ok(parts.extensions.get::<Caller>().cloned().unwrap_or_else(Caller::anonymous))
    }
}

/// One line of the keys file.
#[derive(Clone)]
struct KeyEntry {
    tenant: String,
    admin: bool,
    /// The Argon2 PHC string.
    hash: String,
}

impl std::fmt::Debug for KeyEntry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the hash: logs and panics carry no key material.
        f.debug_struct("KeyEntry").field("tenant", &self.tenant).field("admin", &self.admin).finish_non_exhaustive()
    }
}

/// Whether `name` may name a tenant: 1 to 64 of `A-Z a-z 0-9 _ . -`.
pub fn valid_tenant_name(name: &str) -> bool {
    (1..=64).contains(&name.len()) && name.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'-'))
}

/// Parse a keys file's text; errors name the line (1-based) and never quote a hash.
fn parse_keys(text: &str, origin: &str) -> Result<Vec<KeyEntry>, String> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let n = i + 1;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |what: &str| format!("{origin} line {n}: {what}");
        let Some((name, rest)) = line.split_once(':') else {
            return Err(err("expected `name: hash` (or `name: hash admin`)"));
        };
        let name = name.trim();
        if !valid_tenant_name(name) {
            return Err(err("the tenant name must be 1 to 64 of A-Z, a-z, 0-9, `_`, `.`, `-`"));
        }
        let mut words = rest.split_whitespace();
        let Some(hash) = words.next() else { return Err(err("no hash after the tenant name")) };
        let admin = match (words.next(), words.next()) {
            (None, _) => false,
            (Some("admin"), None) => true,
            _ => return Err(err("after the hash only the word `admin` may follow")),
        };
        let parsed = PasswordHash::new(hash)
            .map_err(|e| err(&format!("the hash is not a PHC string ({e}); make one with `isac-uav hash-key`")))?;
        if !matches!(parsed.algorithm.as_str(), "argon2id" | "argon2i" | "argon2d") {
            return Err(err(&format!("the hash's algorithm `{}` is not Argon2", parsed.algorithm)));
        }
        if parsed.hash.is_none() {
            return Err(err("the PHC string has no hash"));
        }
        out.push(KeyEntry { tenant: name.to_string(), admin, hash: hash.to_string() });
    }
    Ok(out)
}

/// Read and parse the keys file at `path`.
pub fn load_keys_file(path: &Path) -> Result<usize, String> {
    read_keys(path).map(|k| k.len())
}

fn read_keys(path: &Path) -> Result<Vec<KeyEntry>, String> {
    let origin = format!("keys file `{}`", path.display());
    let text = std::fs::read_to_string(path).map_err(|e| format!("{origin}: cannot read it: {e}"))?;
    parse_keys(&text, &origin)
}

/// The line of the keys file for `key` as tenant `name` (Argon2id, the crate's default
/// parameters: 19 MiB, 2 passes, 1 lane).
pub fn hash_key_line(name: &str, key: &str, admin: bool) -> Result<String, String> {
    if !valid_tenant_name(name) {
        return Err("the tenant name must be 1 to 64 of A-Z, a-z, 0-9, `_`, `.`, `-`".into());
    }
    if key.len() < 16 {
        return Err("the key must be at least 16 characters (use a random one: `openssl rand -hex 32`)".into());
    }
    let salt = SaltString::encode_b64(uuid::Uuid::new_v4().as_bytes()).map_err(|e| e.to_string())?;
    let hash = Argon2::default().hash_password(key.as_bytes(), &salt).map_err(|e| e.to_string())?;
    Ok(format!("{name}: {hash}{}", if admin { " admin" } else { "" }))
}

/// Most wrong keys remembered (then forgotten all at once).
const MAX_REMEMBERED_WRONG: usize = 1024;

/// The keys in force and what was learned about presented keys.
pub struct Auth {
    /// `--api-key`: the tenant `default`.
    single: Option<String>,
    /// `--api-keys-file`.
    file: Option<PathBuf>,
    entries: RwLock<Arc<Vec<KeyEntry>>>,
    /// SHA-256 of a presented key → its caller (right keys) or None (wrong ones).
    known: Mutex<HashMap<[u8; 32], Option<Caller>>>,
    wrong: AtomicU64,
    /// Bumped by every reload: a verification begun before it is not remembered.
    generation: AtomicU64,
    /// One hash at a time.
    hashing: tokio::sync::Semaphore,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Auth").field("single", &self.single.is_some()).field("file", &self.file).finish_non_exhaustive()
    }
}

impl Auth {
    /// The keys of `--api-key` and `--api-keys-file` (read now; an error names the line).
    pub fn new(single: Option<String>, file: Option<PathBuf>) -> Result<Auth, String> {
        let entries = match &file {
            Some(p) => read_keys(p)?,
            None => Vec::new(),
        };
        Ok(Auth {
            single,
            file,
            entries: RwLock::new(Arc::new(entries)),
            known: Mutex::new(HashMap::new()),
            wrong: AtomicU64::new(0),
            generation: AtomicU64::new(0),
            hashing: tokio::sync::Semaphore::new(1),
        })
    }

    /// Whether any key is configured (else every request is [`Caller::anonymous`]).
    pub fn enabled(&self) -> bool {
        self.single.is_some() || self.file.is_some()
    }

    /// The tenant names of the keys file (the bounded set `/metrics` labels with).
    pub fn tenants(&self) -> Vec<String> {
        let mut names: Vec<String> = self.entries.read().unwrap_or_else(|e| e.into_inner()).iter().map(|e| e.tenant.clone()).collect();
        names.sort();
        names.dedup();
        names
    }

    /// Read the keys file again (SIGHUP). On an error the keys in force stay.
    pub fn reload(&self) -> Result<usize, String> {
        let Some(path) = &self.file else { return Ok(0) };
        let entries = read_keys(path)?;
        let n = entries.len();
        *self.entries.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(entries);
        self.generation.fetch_add(1, Ordering::SeqCst);
        self.known.lock().unwrap_or_else(|e| e.into_inner()).clear();
        self.wrong.store(0, Ordering::SeqCst);
        Ok(n)
    }

    /// The caller presenting `token`, or None for a wrong key.
    pub async fn authenticate(&self, token: &str) -> Option<Caller> {
        if let Some(key) = &self.single {
            if key_matches(key.as_bytes(), token.as_bytes()) {
                return Some(Caller {
                    tenant: DEFAULT_TENANT.to_string(),
                    admin: false,
                    scope: idempotency_scope(Some(token)),
                    named: false,
                });
            }
        }
        self.file.as_ref()?;
        let digest: [u8; 32] = {
            use sha2::Digest;
            sha2::Sha256::digest(token.as_bytes()).into()
        };
        if let Some(known) = self.known.lock().unwrap_or_else(|e| e.into_inner()).get(&digest) {
            return known.clone();
        }
        let _turn = self.hashing.acquire().await.ok()?;
        // Another request may have verified it while this one waited.
        if let Some(known) = self.known.lock().unwrap_or_else(|e| e.into_inner()).get(&digest) {
            return known.clone();
        }
        let generation = self.generation.load(Ordering::SeqCst);
        let entries = self.entries.read().unwrap_or_else(|e| e.into_inner()).clone();
        let token = token.to_string();
        let found = tokio::task::spawn_blocking(move || verify(&entries, &token)).await.ok().flatten();
        let mut known = self.known.lock().unwrap_or_else(|e| e.into_inner());
        if self.generation.load(Ordering::SeqCst) == generation {
            if found.is_none() && self.wrong.fetch_add(1, Ordering::SeqCst) as usize >= MAX_REMEMBERED_WRONG {
                known.retain(|_, v| v.is_some());
                self.wrong.store(1, Ordering::SeqCst);
            }
            known.insert(digest, found.clone());
        }
        found
    }
}

/// The caller of the first entry whose hash `token` matches (every entry is tried: the time
/// does not depend on which one matches).
fn verify(entries: &[KeyEntry], token: &str) -> Option<Caller> {
    let mut found = None;
    for e in entries {
        let Ok(parsed) = PasswordHash::new(&e.hash) else { continue };
        if Argon2::default().verify_password(token.as_bytes(), &parsed).is_ok() && found.is_none() {
            found = Some(Caller {
                tenant: e.tenant.clone(),
                admin: e.admin,
                scope: format!("tenant:{}", e.tenant),
                named: true,
            });
        }
    }
    found
}

/// Whether `path` needs a key under this configuration.
pub fn is_protected(path: &str, metrics_require_key: bool) -> bool {
    path == "/v1" || path.starts_with("/v1/") || (metrics_require_key && path == "/metrics")
}

/// Constant-time comparison: the work depends only on the configured key's length, never on
/// the content of the presented one or where it differs.
pub fn key_matches(expected: &[u8], presented: &[u8]) -> bool {
    let mut equal = (expected.len() as u64).ct_eq(&(presented.len() as u64));
    for (i, e) in expected.iter().enumerate() {
        let p = presented.get(i).copied().unwrap_or(0);
        equal &= e.ct_eq(&p);
    }
    bool::from(equal)
}

/// The token of `Authorization: Bearer <token>`, if the request has one.
pub fn bearer_token(headers: &axum::http::HeaderMap) -> Option<&str> {
    let value = headers.get(header::AUTHORIZATION)?.to_str().ok()?.trim();
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

fn authorization_headers(headers: &HeaderMap) -> usize {
    headers.get_all(header::AUTHORIZATION).iter().count()
}

/// Middleware: who the caller is (a [`Caller`] extension), or 401/400.
pub async fn require_key(State(state): State<AppState>, mut req: Request, next: Next) -> Response {
    let path = req.uri().path();
    let protected = is_protected(path, state.config.metrics_require_key);
    if protected && authorization_headers(req.headers()) > 1 {
        return AppError::BadRequest("more than one `Authorization` header".into()).into_response();
    }
    let auth = &state.auth;
    if !auth.enabled() || !protected {
        // No keys: one tenant for everyone, but a client's idempotency keys stay its own when
        // it presents a bearer token anyway (issue 16), as before tenants.
        let scope = idempotency_scope(bearer_token(req.headers()));
        req.extensions_mut().insert(Caller { scope, ..Caller::anonymous() });
        return next.run(req).await;
    }
    let is_metrics = path == "/metrics";
    let caller = match bearer_token(req.headers()) {
        Some(token) => auth.authenticate(token).await,
        None => return AppError::Unauthorized("missing `Authorization: Bearer <key>`".into()).into_response(),
    };
    match caller {
        None => AppError::Unauthorized("invalid API key".into()).into_response(),
        // The metrics carry every tenant's name: an operator's (or the one `--api-key`'s).
        Some(c) if is_metrics && c.named && !c.admin => {
            AppError::Unauthorized("`/metrics` needs an admin key".into()).into_response()
        }
        Some(c) => {
            if c.named {
                state.metrics.tenant_request(&c.tenant);
            }
            req.extensions_mut().insert(c);
            next.run(req).await
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_keys_file_parses_and_its_errors_name_the_line() {
        let line = hash_key_line("lab-a", "0123456789abcdef0123", false).unwrap();
        let admin = hash_key_line("ops", "fedcba9876543210fedc", true).unwrap();
        let text = format!("# keys\n\n{line}\n{admin}\n");
        let keys = parse_keys(&text, "f").unwrap();
        assert_eq!(keys.len(), 2);
        assert_eq!((keys[0].tenant.as_str(), keys[0].admin), ("lab-a", false));
        assert_eq!((keys[1].tenant.as_str(), keys[1].admin), ("ops", true));
        assert_eq!(verify(&keys, "0123456789abcdef0123").map(|c| c.tenant), Some("lab-a".into()));
        assert_eq!(verify(&keys, "fedcba9876543210fedc").map(|c| c.admin), Some(true));
        assert_eq!(verify(&keys, "0123456789abcdef0124"), None);
        let hash = line.split_once(": ").unwrap().1.to_string();
        for (bad, n, what) in [
            (format!("{line}\nno colon here\n"), 2, "expected"),
            (format!("\n\nbad name!: {hash}\n"), 3, "tenant name"),
            ("a: not-a-phc\n".to_string(), 1, "PHC"),
            (format!("a: {hash} root\n"), 1, "admin"),
            ("a:\n".to_string(), 1, "no hash"),
            ("a: $pbkdf2-sha256$i=1000$c2FsdHNhbHQ$aGFzaGhhc2hoYXNoaGFzaA\n".to_string(), 1, "not Argon2"),
        ] {
            let e = parse_keys(&bad, "keys file `k`").unwrap_err();
            assert!(e.starts_with(&format!("keys file `k` line {n}:")) && e.contains(what), "{e}");
            assert!(!e.contains(&hash), "an error quotes no hash: {e}");
        }
        assert!(hash_key_line("a", "short", false).is_err());
        assert!(hash_key_line("", "0123456789abcdef0123", false).is_err());
    }
}
