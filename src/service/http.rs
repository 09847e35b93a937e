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
//! * **Unread request bodies**: a response sent before its request body was read to the end
//!   (a 413 over the body limit) carries `Connection: close`, and the socket is closed lingering
//!   (FIN, then the rest of the body read and discarded, bounded in time and bytes), so the
//!   client neither reuses the closing connection nor loses the response to a TCP reset.
//!
//! Handlers keep working as under `axum::serve`: streaming bodies (SSE) are passed through
//! frame by frame, and [`axum::extract::ConnectInfo<SocketAddr>`] carries the peer address.
//! Only HTTP/1.1 (and 1.0) is spoken, as with axum's default features; HTTP upgrades
//! (WebSocket) are not enabled.

use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::net::SocketAddr;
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
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        ConnectionLimits {
            header_read_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            max_connections: 4096,
        }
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
        let connection = Connection::new(stream, remote, &http, router.clone(), limits.idle_timeout);
        let stopping = stopping_rx.clone();
        connections.spawn(async move {
            connection.run(stopping).await;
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
}

impl hyper::body::Body for WatchedBody {
    type Data = Bytes;
    type Error = hyper::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, hyper::Error>>> {
        let frame = Pin::new(&mut self.inner).poll_frame(cx);
        if matches!(frame, Poll::Ready(None)) || self.inner.is_end_stream() {
            self.read_to_end.store(true, Ordering::Release);
        }
        frame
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
}

type ResponseFuture = Pin<Box<dyn Future<Output = Result<hyper::Response<TrackedBody>, Infallible>> + Send>>;

impl hyper::service::Service<hyper::Request<Incoming>> for ConnectionService {
    type Response = hyper::Response<TrackedBody>;
    type Error = Infallible;
    type Future = ResponseFuture;

    fn call(&self, request: hyper::Request<Incoming>) -> ResponseFuture {
        use hyper::body::Body as _;
        let in_flight = self.activity.begin();
        let read_to_end = Arc::new(AtomicBool::new(request.body().is_end_stream()));
        let watched = read_to_end.clone();
        let mut request = request.map(|inner| Body::new(WatchedBody { inner, read_to_end: watched }));
        request.extensions_mut().insert(ConnectInfo(self.remote));
        let response = self.router.clone().oneshot(request);
        Box::pin(async move {
            let mut response = response.await.unwrap_or_else(|never| match never {});
            if !read_to_end.load(Ordering::Acquire) {
                response.headers_mut().insert(hyper::header::CONNECTION, hyper::header::HeaderValue::from_static("close"));
            }
            Ok(response.map(|body| TrackedBody { body, _in_flight: in_flight }))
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
    fn new(stream: TcpStream, remote: SocketAddr, http: &http1::Builder, router: Router, idle_timeout: Duration) -> Self {
        let activity = Activity::new();
        let service = ConnectionService { router, activity: activity.clone(), remote };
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
/// in about 1 of 6 runs of `tests/hostile.rs`). So, as web servers do ("lingering close"),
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
