//! The connection layer (issue 8, "Connections" and part of "Shutdown"): a hand-written accept
//! loop over hyper's HTTP/1.1 server that replaces `axum::serve`.
//!
//! `axum::serve` has no header timeout, no idle timeout, no connection cap, and its graceful
//! shutdown waits for every connection to close on its own. Measured against it:
//!
//! * a client trickling a request header one byte every 5 s held SIGTERM for 70 s;
//! * 5,000 idle connections took the RSS from 13 MB to 237 MB;
//! * near 20,000 connections the server logged `accept error: Too many open files` (and then
//!   slept and retried forever, at the `error` level, once a second).
//!
//! [`serve`] fixes each of these:
//!
//! * **Header timeout** ([`ConnectionLimits::header_read_timeout`]): hyper's own HTTP/1 header
//!   timer closes a connection whose request head has not fully arrived in time (slowloris).
//! * **Idle timeout** ([`ConnectionLimits::idle_timeout`]): hyper has none, so every connection
//!   counts its requests in flight (from the handler's call until hyper drops the response
//!   body, i.e. the body has been sent or the client went away) and is closed once it has had
//!   none for that long. A long poll or an SSE stream is a request in flight: it is never cut
//!   by the idle timeout, however long it lasts.
//! * **Connection cap** ([`ConnectionLimits::max_connections`]): a semaphore permit is taken
//!   *before* `accept`, so at the cap the loop simply stops accepting and further clients wait in
//!   the kernel's listen backlog (backpressure) until a connection closes. Nothing is accepted
//!   only to be dropped, and nothing spins.
//! * **Accept errors** (`EMFILE`, `ENFILE`, `ENOBUFS`, ...): logged at WARN at most once per
//!   second (with the count of suppressed repeats), then a short sleep, never a hot loop.
//! * **Shutdown**: when the shutdown future resolves the listener is closed at once; every
//!   connection with no request in flight (idle keep-alive, or a request head still trickling
//!   in) is closed immediately; the others get hyper's graceful shutdown (finish the current
//!   response, then close), for at most `grace`. Whatever is left then is aborted, and [`serve`]
//!   returns only after every connection task has ended: none outlives it.
//!
//! * **Slow request bodies** ([`ConnectionLimits::body_timeout`],
//!   [`ConnectionLimits::min_body_rate`]): hyper times out headers only, so a client could send a
//!   complete header with `Content-Length: 4000000` and then one byte a second, and hold its
//!   connection (and, with enough of them, every connection) for as long as it liked. Every
//!   request body is read against a whole-body deadline and a minimum rate (after a short
//!   grace); a body that falls behind fails with [`BodyTooSlow`], which the handlers answer
//!   with a 408 and `Connection: close`.
//! * **Per-client connection cap** ([`ConnectionLimits::max_client_connections`]): one peer
//!   address holds at most this many connections; a connection beyond it is answered with a
//!   429 problem and closed at once, so one client (slow or not) cannot take every place of the
//!   global cap. Behind a proxy (`--trust-forwarded-for`) every peer is the proxy, so the cap
//!   counts the requests in flight of each `X-Forwarded-For` client instead (429 beyond it).
//!
//! * **Unread request bodies**: a response sent before its request body was read to the end
//!   (a 413 over the body limit) carries `Connection: close`, and the socket is closed lingering
//!   (FIN, then the rest of the body read and discarded, bounded in time and bytes), so the
//!   client neither reuses the closing connection nor loses the response to a TCP reset.
//!
//! Handlers keep working as under `axum::serve`: streaming bodies (SSE) are passed through
//! frame by frame, and [`axum::extract::ConnectInfo<SocketAddr>`] carries the peer address.
//! Only HTTP/1.1 (and 1.0) is spoken, as with axum's default features; HTTP upgrades
//! (WebSocket) are not enabled.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Body;
use axum::extract::ConnectInfo;
use axum::Router;
use hyper::body::{Bytes, Frame, Incoming, SizeHint};
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Notify, Semaphore};
use tokio::task::JoinSet;
use tokio::time::Instant;
use tower::ServiceExt as _;

/// Limits of the connection layer.
#[derive(Debug, Clone)]
pub struct ConnectionLimits {
    /// Longest time to receive a request's full header, from the first byte or from the
    /// connection's start / the previous response.
    ///
    /// This is hyper's HTTP/1 header timer: it starts when hyper begins waiting for a request
    /// head, which is at the connection's start and right after each response. So it also bounds
    /// the silence of an idle keep-alive connection: such a connection is closed after
    /// `min(header_read_timeout, idle_timeout)`. It defeats the slowloris client that held
    /// SIGTERM for 70 s by trickling one header byte every 5 s. Must be non-zero.
    pub header_read_timeout: Duration,
    /// A keep-alive connection with no request in flight is closed after this long (counted from
    /// the connection's start or the end of its last response). A request in flight (a long
    /// poll, an SSE stream) keeps its connection open however long it runs.
    pub idle_timeout: Duration,
    /// Most open connections; further accepts wait (backpressure, not an error storm) until one
    /// closes.
    ///
    /// Every connection costs one file descriptor (and its buffers, ~45 KB of RSS measured with
    /// `axum::serve`), so this must stay well below the process's `RLIMIT_NOFILE` soft limit,
    /// leaving room for the listener, the epoll instance, the SQLite database and journal, and
    /// logs. Past that limit `accept` fails with `EMFILE` and *every* new client fails, where
    /// below the cap a new client merely waits. 4096 suits a service unit with
    /// `LimitNOFILE=` 8192 or more (the observed failure was near 20,000 fds); on a host with the
    /// common 1024 soft limit use a lower cap (e.g. 768). [`serve`] warns at start when the cap
    /// does not fit the limit.
    pub max_connections: usize,
    /// Longest time to receive a request's whole body, from the end of its header.
    pub body_timeout: Duration,
    /// Slowest accepted request body, bytes per second, averaged from the end of the header
    /// (after [`BODY_RATE_GRACE`]); 0 for no minimum.
    pub min_body_rate: u64,
    /// Most connections of one peer address (with `trust_forwarded_for`: most requests in
    /// flight of one `X-Forwarded-For` client).
    pub max_client_connections: usize,
    /// The client of a request is the first `X-Forwarded-For` address (behind a proxy).
    pub trust_forwarded_for: bool,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        ConnectionLimits {
            header_read_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            max_connections: 4096,
            body_timeout: Duration::from_secs(30),
            min_body_rate: 4096,
            max_client_connections: 256,
            trust_forwarded_for: false,
        }
    }
}

/// How long a request body may lag behind [`ConnectionLimits::min_body_rate`] at its start (a
/// client's first segments, a slow start of TCP).
pub const BODY_RATE_GRACE: Duration = Duration::from_secs(2);

/// The error of a request body that came too slowly: past the whole-body deadline, or below
/// the minimum rate. Handlers answer it with 408 ([`is_body_too_slow`]).
#[derive(Debug, Clone)]
pub struct BodyTooSlow(pub String);

impl std::fmt::Display for BodyTooSlow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "request body too slow: {}", self.0)
    }
}

impl std::error::Error for BodyTooSlow {}

/// Whether `e` (or an error it wraps) is a [`BodyTooSlow`]: the detail, if so.
pub fn is_body_too_slow(e: &(dyn std::error::Error + 'static)) -> Option<String> {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(err) = cur {
        if let Some(slow) = err.downcast_ref::<BodyTooSlow>() {
            return Some(slow.to_string());
        }
        cur = err.source();
    }
    None
}

/// Connections (or requests in flight) per client, for the per-client cap.
#[derive(Default)]
struct ClientCounts {
    counts: Mutex<HashMap<IpAddr, usize>>,
}

impl ClientCounts {
    /// A place for `ip`, unless it holds `cap` already.
    fn enter(self: &Arc<Self>, ip: IpAddr, cap: usize) -> Option<ClientPlace> {
        let mut counts = self.counts.lock().unwrap_or_else(|e| e.into_inner());
        let n = counts.entry(ip).or_insert(0);
        if *n >= cap {
            return None;
        }
        *n += 1;
        Some(ClientPlace { counts: self.clone(), ip })
    }
}

/// One client's place: given back when dropped.
struct ClientPlace {
    counts: Arc<ClientCounts>,
    ip: IpAddr,
}

impl Drop for ClientPlace {
    fn drop(&mut self) {
        let mut counts = self.counts.counts.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = counts.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                counts.remove(&self.ip);
            }
        }
    }
}

/// The answer to a connection over its client's cap: a 429 problem, then the socket closes.
fn over_cap_response(cap: usize) -> Vec<u8> {
    let body = serde_json::json!({
        "type": format!("{}too-many-connections", super::error::PROBLEM_BASE),
        "title": "Too many connections from this client",
        "status": 429,
        "detail": format!("this client already holds {cap} connections (--max-client-connections); close one or retry later"),
    })
    .to_string();
    format!(
        "HTTP/1.1 429 Too Many Requests\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Answer a connection over its client's cap and close it, bounded in time.
async fn refuse(mut stream: TcpStream, cap: usize) {
    use tokio::io::AsyncWriteExt as _;
    let answer = over_cap_response(cap);
    if tokio::time::timeout(LINGER, stream.write_all(&answer)).await.is_ok() {
        lingering_close(stream).await;
    }
}

/// File descriptors kept free for everything that is not a client connection.
const RESERVED_FDS: u64 = 64;
/// Shortest interval between two WARN lines about failing `accept`s.
const ACCEPT_WARN_INTERVAL: Duration = Duration::from_secs(1);
/// Pause after an `accept` error that is not about one connection (`EMFILE`, `ENOBUFS`...): the
/// failing connection stays in the backlog, so retrying at once would fail again at once.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(100);

/// Serve `router` on `listener` until `shutdown` resolves, with the [`ConnectionLimits`]; then
/// stop accepting, close idle connections at once, let requests in flight finish for at most
/// `grace`, abort what remains and return (see the [module docs](self)).
///
/// Handlers can extract [`ConnectInfo<SocketAddr>`]. Errors of single connections (timeouts,
/// resets, malformed requests) are logged at DEBUG and never end the server; `Err` is not
/// returned today (the `io::Result` keeps the signature of a server that may fail to start).
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
    grace: Duration,
) -> io::Result<()> {
    let max_connections = limits.max_connections.max(1);
    warn_if_over_fd_limit(max_connections);
    let permits = Arc::new(Semaphore::new(max_connections));
    let clients = Arc::new(ClientCounts::default());
    let client_cap = limits.max_client_connections.max(1);
    let mut http = http1::Builder::new();
    http.timer(TokioTimer::new()).header_read_timeout(limits.header_read_timeout).keep_alive(true);
    // `true` once shutdown has begun; every connection task watches it.
    let (stopping_tx, stopping_rx) = watch::channel(false);
    let mut connections: JoinSet<()> = JoinSet::new();
    let mut accept_errors = AcceptErrorLog::default();
    let mut shutdown = std::pin::pin!(shutdown);

    loop {
        while let Some(done) = connections.try_join_next() {
            log_join(done);
        }
        // The permit comes first: at the cap, stop calling `accept` (clients queue in the backlog).
        let permit = tokio::select! {
            biased;
            () = &mut shutdown => break,
            permit = permits.clone().acquire_owned() => permit.expect("the semaphore is never closed"),
        };
        let (stream, remote) = tokio::select! {
            biased;
            () = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(e) if is_connection_error(&e) => continue,
                Err(e) => {
                    accept_errors.record(&e);
                    tokio::select! {
                        biased;
                        () = &mut shutdown => break,
                        () = tokio::time::sleep(ACCEPT_ERROR_PAUSE) => continue,
                    }
                }
            },
        };
        // Small writes (SSE events) go out at once rather than after Nagle's delay.
        let _ = stream.set_nodelay(true);
        // One peer holds at most its share of the connections (behind a trusted proxy every
        // peer is the proxy: its clients are counted per request instead).
        let place = if limits.trust_forwarded_for {
            None
        } else {
            match clients.enter(remote.ip(), client_cap) {
                Some(place) => Some(place),
                None => {
                    tracing::debug!(%remote, cap = client_cap, "connection over its client's cap; refused");
                    connections.spawn(async move {
                        refuse(stream, client_cap).await;
                        drop(permit);
                    });
                    continue;
                }
            }
        };
        let pace = Pace::limits(&limits);
        let forwarded = limits.trust_forwarded_for.then(|| (clients.clone(), client_cap));
        let connection = Connection::new(stream, remote, &http, router.clone(), limits.idle_timeout, pace, forwarded);
        let stopping = stopping_rx.clone();
        connections.spawn(async move {
            connection.run(stopping).await;
            drop(place);
            drop(permit);
        });
    }

    drop(listener);
    while let Some(done) = connections.try_join_next() {
        log_join(done);
    }
    tracing::info!(connections = connections.len(), grace_ms = grace.as_millis() as u64, "closing connections");
    stopping_tx.send_replace(true);
    let drained = tokio::time::timeout(grace, async {
        while let Some(done) = connections.join_next().await {
            log_join(done);
        }
    })
    .await;
    if drained.is_err() {
        tracing::warn!(connections = connections.len(), "shutdown grace elapsed; dropping the remaining connections");
        connections.shutdown().await;
    }
    Ok(())
}

fn log_join(done: Result<(), tokio::task::JoinError>) {
    if let Err(e) = done {
        if e.is_panic() {
            tracing::error!(error = %e, "connection task panicked");
        }
    }
}

/// Errors of `accept` that concern one connection only (retry at once, like `axum::serve`).
fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused | io::ErrorKind::ConnectionAborted | io::ErrorKind::ConnectionReset
    )
}

/// Rate limit of the WARN about failing `accept`s: one line per [`ACCEPT_WARN_INTERVAL`].
#[derive(Default)]
struct AcceptErrorLog {
    last_warn: Option<Instant>,
    suppressed: u64,
}

impl AcceptErrorLog {
    fn record(&mut self, e: &io::Error) {
        let now = Instant::now();
        if self.last_warn.is_some_and(|t| now.duration_since(t) < ACCEPT_WARN_INTERVAL) {
            self.suppressed += 1;
            return;
        }
        tracing::warn!(error = %e, suppressed = self.suppressed, "accept error; pausing accepts briefly");
        self.last_warn = Some(now);
        self.suppressed = 0;
    }
}

/// `RLIMIT_NOFILE`'s soft limit, read from `/proc/self/limits` (Linux; `None` elsewhere).
fn open_files_soft_limit() -> Option<u64> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    let line = limits.lines().find(|l| l.starts_with("Max open files"))?;
    line["Max open files".len()..].split_whitespace().next()?.parse().ok()
}

fn warn_if_over_fd_limit(max_connections: usize) {
    if let Some(limit) = open_files_soft_limit() {
        if max_connections as u64 + RESERVED_FDS > limit {
            tracing::warn!(
                max_connections,
                open_files_limit = limit,
                "the connection cap does not fit the open-file limit: raise the limit (LimitNOFILE, ulimit -n) or lower the cap, or accepts will fail with EMFILE before the cap is reached"
            );
        }
    }
}

/// Requests in flight on one connection, and since when it has had none.
struct Activity {
    state: Mutex<ActivityState>,
    /// Signalled when the last request in flight ends (the idle clock starts again).
    became_idle: Notify,
}

struct ActivityState {
    in_flight: usize,
    idle_since: Instant,
}

impl Activity {
    fn new() -> Arc<Self> {
        Arc::new(Activity {
            state: Mutex::new(ActivityState { in_flight: 0, idle_since: Instant::now() }),
            became_idle: Notify::new(),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, ActivityState> {
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn begin(self: &Arc<Self>) -> InFlight {
        self.lock().in_flight += 1;
        InFlight(self.clone())
    }

    /// When the connection becomes closable for idleness; `None` while a request is in flight.
    fn idle_deadline(&self, idle_timeout: Duration) -> Option<Instant> {
        let state = self.lock();
        (state.in_flight == 0).then(|| state.idle_since + idle_timeout)
    }

    fn is_idle(&self) -> bool {
        self.lock().in_flight == 0
    }
}

/// One request in flight: from the handler's call until its response body is dropped.
struct InFlight(Arc<Activity>);

impl Drop for InFlight {
    fn drop(&mut self) {
        let idle = {
            let mut state = self.0.lock();
            state.in_flight -= 1;
            state.idle_since = Instant::now();
            state.in_flight == 0
        };
        if idle {
            self.0.became_idle.notify_one();
        }
    }
}

/// A response body that keeps its request counted as in flight until hyper drops it (after the
/// last frame was written, or when the connection closed).
struct TrackedBody {
    body: Body,
    _in_flight: InFlight,
    /// The forwarded client's place, held as long as the request is in flight.
    _place: Option<ClientPlace>,
}

/// The problem document of a request over its forwarded client's cap.
fn over_cap_body(cap: usize) -> String {
    serde_json::json!({
        "type": format!("{}too-many-connections", super::error::PROBLEM_BASE),
        "title": "Too many requests in flight from this client",
        "status": 429,
        "detail": format!("this client already has {cap} requests in flight (--max-client-connections); retry later"),
    })
    .to_string()
}

impl hyper::body::Body for TrackedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

/// A request body that records whether it was read to its end. A response sent before that
/// (a 413 for a body over the limit, an error the handler found before it needed the body)
/// makes hyper close the connection afterwards, and the response must say so: a client told
/// nothing would send its next request on the closing connection (hyper's `IncompleteMessage`).
struct WatchedBody {
    inner: Incoming,
    read_to_end: Arc<AtomicBool>,
    /// The deadline and minimum rate of the body (None once it has ended).
    pace: Option<BodyPace>,
}

/// The whole-body deadline and the minimum rate of a request body.
#[derive(Debug, Clone, Copy)]
struct Pace {
    body_timeout: Duration,
    min_rate: u64,
}

impl Pace {
    fn limits(limits: &ConnectionLimits) -> Pace {
        Pace { body_timeout: limits.body_timeout, min_rate: limits.min_body_rate }
    }
}

/// A body's progress against its [`Pace`], with the timer that wakes its reader when it falls
/// behind (a client that sends nothing more never wakes it otherwise).
struct BodyPace {
    pace: Pace,
    started: Instant,
    received: u64,
    timer: Pin<Box<tokio::time::Sleep>>,
}

impl BodyPace {
    fn new(pace: Pace) -> BodyPace {
        let started = Instant::now();
        BodyPace { pace, started, received: 0, timer: Box::pin(tokio::time::sleep_until(started + pace.body_timeout)) }
    }

    /// When the body is late: at the whole-body deadline, or when what has arrived falls
    /// below the minimum rate (counted after the grace).
    fn deadline(&self) -> Instant {
        let whole = self.started + self.pace.body_timeout;
        if self.pace.min_rate == 0 {
            return whole;
        }
        let by_rate = Duration::from_secs_f64(self.received as f64 / self.pace.min_rate as f64);
        whole.min(self.started + BODY_RATE_GRACE + by_rate)
    }

    fn too_slow(&self) -> BodyTooSlow {
        let elapsed = self.started.elapsed();
        if elapsed >= self.pace.body_timeout {
            BodyTooSlow(format!("not complete within {} s (--body-timeout-s)", self.pace.body_timeout.as_secs_f64()))
        } else {
            BodyTooSlow(format!(
                "{} bytes in {:.1} s, below {} bytes/s (--min-body-rate)",
                self.received,
                elapsed.as_secs_f64(),
                self.pace.min_rate
            ))
        }
    }

    /// `Err` once the body is late; else arms the timer for when it would be.
    fn check(&mut self, cx: &mut Context<'_>) -> Result<(), BodyTooSlow> {
        let deadline = self.deadline();
        if Instant::now() >= deadline {
            return Err(self.too_slow());
        }
        if self.timer.deadline() != deadline {
            self.timer.as_mut().reset(deadline);
        }
        match self.timer.as_mut().poll(cx) {
            Poll::Ready(()) => Err(self.too_slow()),
            Poll::Pending => Ok(()),
        }
    }
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

impl hyper::body::Body for WatchedBody {
    type Data = Bytes;
    type Error = BoxError;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, BoxError>>> {
        let this = &mut *self;
        let frame = Pin::new(&mut this.inner).poll_frame(cx);
        if matches!(frame, Poll::Ready(None)) || this.inner.is_end_stream() {
            this.read_to_end.store(true, Ordering::Release);
            this.pace = None;
        }
        if let (Poll::Ready(Some(Ok(f))), Some(pace)) = (&frame, this.pace.as_mut()) {
            pace.received += f.data_ref().map_or(0, |d| d.len() as u64);
        }
        if let Some(pace) = this.pace.as_mut() {
            // Checked on every poll, so a body that trickles in steadily but too slowly fails too.
            if let Err(slow) = pace.check(cx) {
                this.pace = None;
                return Poll::Ready(Some(Err(Box::new(slow))));
            }
        }
        frame.map(|f| f.map(|r| r.map_err(BoxError::from)))
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// The per-connection hyper service: counts the request in flight, adds
/// [`ConnectInfo<SocketAddr>`] and calls the router.
struct ConnectionService {
    router: Router,
    activity: Arc<Activity>,
    remote: SocketAddr,
    pace: Pace,
    /// Behind a trusted proxy: the requests in flight per `X-Forwarded-For` client, and its cap.
    forwarded: Option<(Arc<ClientCounts>, usize)>,
}

/// The first `X-Forwarded-For` address of a request, if it is one.
fn forwarded_client(headers: &hyper::HeaderMap) -> Option<IpAddr> {
    headers.get("x-forwarded-for")?.to_str().ok()?.split(',').next()?.trim().parse().ok()
}

type ResponseFuture = Pin<Box<dyn Future<Output = Result<hyper::Response<TrackedBody>, Infallible>> + Send>>;

impl hyper::service::Service<hyper::Request<Incoming>> for ConnectionService {
    type Response = hyper::Response<TrackedBody>;
    type Error = Infallible;
    type Future = ResponseFuture;

    fn call(&self, request: hyper::Request<Incoming>) -> ResponseFuture {
        use hyper::body::Body as _;
        let in_flight = self.activity.begin();
        let ended = request.body().is_end_stream();
        let read_to_end = Arc::new(AtomicBool::new(ended));
        let watched = read_to_end.clone();
        let place = match &self.forwarded {
            Some((counts, cap)) => match forwarded_client(request.headers()).map(|ip| (ip, counts.enter(ip, *cap))) {
                Some((ip, None)) => {
                    tracing::debug!(client = %ip, cap, "request over its forwarded client's cap; refused");
                    let response = hyper::Response::builder()
                        .status(429)
                        .header(hyper::header::CONTENT_TYPE, "application/problem+json")
                        .header(hyper::header::RETRY_AFTER, "1")
                        .body(Body::from(over_cap_body(*cap)))
                        .expect("a valid response");
                    return Box::pin(async move { Ok(response.map(|body| TrackedBody { body, _in_flight: in_flight, _place: None })) });
                }
                Some((_, place)) => place,
                None => None,
            },
            None => None,
        };
        let pace = (!ended).then(|| BodyPace::new(self.pace));
        let mut request = request.map(|inner| Body::new(WatchedBody { inner, read_to_end: watched, pace }));
        request.extensions_mut().insert(ConnectInfo(self.remote));
        let response = self.router.clone().oneshot(request);
        Box::pin(async move {
            let mut response = response.await.unwrap_or_else(|never| match never {});
            if !read_to_end.load(Ordering::Acquire) {
                response.headers_mut().insert(hyper::header::CONNECTION, hyper::header::HeaderValue::from_static("close"));
            }
            Ok(response.map(|body| TrackedBody { body, _in_flight: in_flight, _place: place }))
        })
    }
}

/// One accepted connection: hyper's HTTP/1 state machine plus its idle clock.
struct Connection {
    conn: http1::Connection<TokioIo<TcpStream>, ConnectionService>,
    activity: Arc<Activity>,
    idle_timeout: Duration,
    remote: SocketAddr,
}

impl Connection {
    fn new(
        stream: TcpStream,
        remote: SocketAddr,
        http: &http1::Builder,
        router: Router,
        idle_timeout: Duration,
        pace: Pace,
        forwarded: Option<(Arc<ClientCounts>, usize)>,
    ) -> Self {
        let activity = Activity::new();
        let service = ConnectionService { router, activity: activity.clone(), remote, pace, forwarded };
        let conn = http.serve_connection(TokioIo::new(stream), service);
        Connection { conn, activity, idle_timeout, remote }
    }

    /// Drive the connection until it closes, its idle timeout passes, or shutdown closes it.
    async fn run(self, mut stopping: watch::Receiver<bool>) {
        let Connection { mut conn, activity, idle_timeout, remote } = self;
        let mut draining = false;
        loop {
            let idle_deadline = activity.idle_deadline(idle_timeout);
            // Far enough never to fire; the branch is disabled anyway while a request is in flight.
            let wake_at = idle_deadline.unwrap_or_else(|| Instant::now() + Duration::from_secs(86_400));
            tokio::select! {
                result = std::future::poll_fn(|cx| conn.poll_without_shutdown(cx)) => {
                    match result {
                        Ok(()) => break,
                        // A broken or timed-out request (a slow header): nothing to deliver.
                        Err(e) => {
                            tracing::debug!(%remote, error = %e, "connection ended with an error");
                            return;
                        }
                    }
                }
                _ = stopping.wait_for(|stop| *stop), if !draining => {
                    if activity.is_idle() {
                        // Idle keep-alive, or a request head still arriving: nothing to finish.
                        return;
                    }
                    // Finish the response in flight, then close (keep-alive off).
                    Pin::new(&mut conn).graceful_shutdown();
                    draining = true;
                }
                () = tokio::time::sleep_until(wake_at), if idle_deadline.is_some() => {
                    // A request may have begun since the deadline was computed: check again.
                    if activity.idle_deadline(idle_timeout).is_some_and(|d| d <= Instant::now()) {
                        tracing::debug!(%remote, "closing idle connection");
                        return;
                    }
                }
                () = activity.became_idle.notified(), if idle_deadline.is_none() => {}
            }
        }
        // hyper has written its last response but not closed the socket: close it lingering
        // (not while shutting down, whose grace is for responses in flight).
        if !*stopping.borrow() {
            lingering_close(conn.into_parts().io.into_inner()).await;
        }
    }
}

/// How long, and for how many bytes, [`lingering_close`] reads what a client still sends.
const LINGER: Duration = Duration::from_secs(2);
const LINGER_MAX_BYTES: usize = 4 << 20;

/// Close a socket whose request body may not have been read, without losing the response.
///
/// A response sent before the request body was read (a 413 for a body over the limit, a 4xx
/// for a body the handler did not need) leaves the rest of the body in flight. Closing the
/// socket with unread data makes the kernel answer with a TCP reset, and a reset that reaches
/// the client before it has read the response discards the response from its receive buffer:
/// the client sees a connection error instead of the 413 (seen as hyper's `IncompleteMessage`
/// in about 1 of 6 runs of `tests/it/hostile.rs`). So, as web servers do ("lingering close"),
/// send FIN first (the response is complete), then read and discard what the client still
/// sends until it closes its side, for at most [`LINGER`] and [`LINGER_MAX_BYTES`].
async fn lingering_close(mut stream: TcpStream) {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    if stream.shutdown().await.is_err() {
        return;
    }
    let drain = async {
        let mut buf = [0u8; 16 * 1024];
        let mut drained = 0usize;
        while drained < LINGER_MAX_BYTES {
            match stream.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => drained += n,
            }
        }
    };
    let _ = tokio::time::timeout(LINGER, drain).await;
}
