//! The connection layer (`isac_uav::service::http::serve`, issue 8): header and idle timeouts,
//! the connection cap, bounded shutdown with slow and idle clients, SSE streaming and
//! `ConnectInfo`. Real sockets on 127.0.0.1, small limits, every test a few seconds at most.

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use axum::extract::{ConnectInfo, Path};
use axum::response::sse::{Event, Sse};
use axum::routing::get;
use axum::Router;
use isac_uav::service::http::{serve, ConnectionLimits};
use tokio::net::{TcpListener, TcpSocket, TcpStream};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio::time::Instant;

/// Tests share the process's file descriptors; the fd-counting test runs alone.
static FDS: RwLock<()> = RwLock::new(());

fn shared() -> std::sync::RwLockReadGuard<'static, ()> {
    FDS.read().unwrap_or_else(|e| e.into_inner())
}

/// Hard bound of every test.
const TEST_BOUND: Duration = Duration::from_secs(15);

const REQUEST: &[u8] = b"GET / HTTP/1.1\r\nHost: test\r\n\r\n";

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

/// Counts of the `/sleep/{ms}` handler: started, ran to the end, dropped before the end (and
/// when the last was dropped).
#[derive(Default)]
struct Counters {
    started: AtomicUsize,
    finished: AtomicUsize,
    dropped: AtomicUsize,
    dropped_at: std::sync::Mutex<Option<Instant>>,
}

struct DropCount(Arc<Counters>, bool);

impl Drop for DropCount {
    fn drop(&mut self) {
        if !self.1 {
            *self.0.dropped_at.lock().unwrap() = Some(Instant::now());
            self.0.dropped.fetch_add(1, Ordering::SeqCst);
        }
    }
}

fn router(counters: Arc<Counters>) -> Router {
    Router::new()
        .route("/", get(|| async { "ok" }))
        .route(
            "/sleep/{ms}",
            get(move |Path(delay_ms): Path<u64>| {
                let counters = counters.clone();
                async move {
                    counters.started.fetch_add(1, Ordering::SeqCst);
                    let mut guard = DropCount(counters.clone(), false);
                    tokio::time::sleep(ms(delay_ms)).await;
                    guard.1 = true;
                    counters.finished.fetch_add(1, Ordering::SeqCst);
                    format!("slept {delay_ms}")
                }
            }),
        )
        .route(
            "/sse/{events}/{every_ms}",
            get(|Path((events, every_ms)): Path<(u32, u64)>| async move {
                let stream = futures_util::stream::unfold(0u32, move |i| async move {
                    if i == events {
                        return None;
                    }
                    tokio::time::sleep(ms(every_ms)).await;
                    Some((Ok::<_, Infallible>(Event::default().data(format!("tick {i}"))), i + 1))
                });
                Sse::new(stream)
            }),
        )
        .route("/peer", get(|ConnectInfo(peer): ConnectInfo<SocketAddr>| async move { peer.to_string() }))
}

struct TestServer {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<std::io::Result<()>>,
}

impl TestServer {
    async fn start(router: Router, limits: ConnectionLimits, grace: Duration) -> TestServer {
        // `TcpListener::bind` listens with a backlog of 128; the crowd test queues 150 clients.
        let socket = TcpSocket::new_v4().unwrap();
        socket.bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let listener: TcpListener = socket.listen(1024).unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(serve(
            listener,
            router,
            limits,
            async move {
                let _ = rx.await;
            },
            grace,
        ));
        TestServer { addr, stop: Some(tx), task }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    async fn connect(&self) -> TcpStream {
        TcpStream::connect(self.addr).await.unwrap()
    }

    fn trigger_shutdown(&mut self) {
        let _ = self.stop.take().unwrap().send(());
    }

    fn is_running(&self) -> bool {
        !self.task.is_finished()
    }
}

fn limits(header_ms: u64, idle_ms: u64, max_connections: usize) -> ConnectionLimits {
    // One client (loopback) opens every connection here: its own cap must not be the one tested.
    ConnectionLimits {
        header_read_timeout: ms(header_ms),
        idle_timeout: ms(idle_ms),
        max_connections,
        max_client_connections: usize::MAX,
        ..ConnectionLimits::default()
    }
}

/// Read one response (headers + `Content-Length` body); `None` if the connection closed first.
async fn read_response(stream: &mut TcpStream) -> Option<String> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&buf[..end]).to_string();
            let len: usize = head
                .lines()
                .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-length:").map(|v| v.trim().parse().unwrap()))
                .expect("content-length");
            if buf.len() >= end + 4 + len {
                return Some(String::from_utf8_lossy(&buf[..end + 4 + len]).to_string());
            }
        }
        match read_some(&stream, &mut chunk).await {
            Ok(0) | Err(_) => return None,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
        }
    }
}

/// One request on `stream`, its response.
async fn request(stream: &mut TcpStream, path: &str) -> Option<String> {
    let req = format!("GET {path} HTTP/1.1\r\nHost: test\r\n\r\n");
    write_all(&stream, req.as_bytes()).await.ok()?;
    read_response(stream).await
}

/// Wait until the server closes `stream` (EOF or reset), discarding anything it sends; the time
/// of the close, or `None` if still open at `until`.
async fn closed_at(stream: &mut TcpStream, until: Instant) -> Option<Instant> {
    let mut chunk = [0u8; 1024];
    loop {
        match tokio::time::timeout_at(until, read_some(&stream, &mut chunk)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(Instant::now()),
            Ok(Ok(_)) => {}
        }
    }
}

/// `read` without tokio's `io-util` feature (not enabled in this crate).
async fn read_some(stream: &TcpStream, buf: &mut [u8]) -> std::io::Result<usize> {
    loop {
        stream.readable().await?;
        match stream.try_read(buf) {
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
            result => return result,
        }
    }
}

/// `write_all` without tokio's `io-util` feature.
async fn write_all(stream: &TcpStream, mut data: &[u8]) -> std::io::Result<()> {
    while !data.is_empty() {
        stream.writable().await?;
        match stream.try_write(data) {
            Ok(n) => data = &data[n..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn open_fds() -> usize {
    std::fs::read_dir("/proc/self/fd").unwrap().count()
}

/// Connection sockets of this process with local port `port`: the server's accepted
/// connections (clients still in the listen backlog have no descriptor yet; the listener itself
/// is excluded). Read from `/proc/self/fd` and `/proc/net/tcp`, so other tests' descriptors do
/// not blur it.
fn server_side_sockets(port: u16) -> usize {
    let inodes: std::collections::HashSet<u64> = std::fs::read_dir("/proc/self/fd")
        .unwrap()
        .filter_map(|e| {
            let link = std::fs::read_link(e.ok()?.path()).ok()?;
            link.to_str()?.strip_prefix("socket:[")?.strip_suffix(']')?.parse().ok()
        })
        .collect();
    let table = std::fs::read_to_string("/proc/net/tcp").unwrap();
    table
        .lines()
        .skip(1)
        .filter(|line| {
            let fields: Vec<&str> = line.split_whitespace().collect();
            let local_port = u16::from_str_radix(fields[1].rsplit(':').next().unwrap(), 16).unwrap();
            let listening = fields[3] == "0A";
            let inode: u64 = fields[9].parse().unwrap();
            local_port == port && !listening && inodes.contains(&inode)
        })
        .count()
}

/// 1. A client trickling a request header slower than the header timeout is cut at ≈ the
/// timeout (not before it), and the server keeps serving.
#[tokio::test]
async fn trickled_header_is_cut_at_the_header_timeout() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let header_ms = 300;
        let server = TestServer::start(router(Default::default()), limits(header_ms, 5_000, 64), ms(1_000)).await;
        let started = Instant::now();
        let stream = Arc::new(server.connect().await);
        let writer = stream.clone();
        const HEAD: &[u8] = b"GET / HTTP/1.1\r\nHost: slow.example\r\n\r\n";
        let sent = Arc::new(AtomicUsize::new(0));
        let sent_by_trickle = sent.clone();
        // One byte every 50 ms: the head would take ~1.4 s to arrive.
        let trickle = tokio::spawn(async move {
            for byte in HEAD {
                if write_all(&writer, &[*byte]).await.is_err() {
                    return;
                }
                sent_by_trickle.fetch_add(1, Ordering::SeqCst);
                tokio::time::sleep(ms(50)).await;
            }
        });
        let read_result = tokio::time::timeout(ms(3_000), async {
            let mut chunk = [0u8; 1024];
            while let Ok(1..) = read_some(&stream, &mut chunk).await {}
        })
        .await;
        let elapsed = started.elapsed();
        let sent_at_close = sent.load(Ordering::SeqCst);
        assert!(read_result.is_ok(), "the trickling connection was not closed within 3 s");
        // A timer never fires early, so the lower bound holds on a loaded machine; what cut the
        // connection is told by the trickle, which slows with the machine too: the head was
        // still incomplete (the head's end is not what closed it).
        assert!(elapsed >= ms(header_ms - 20), "closed after {elapsed:?}, before the {header_ms} ms header timeout");
        assert!(sent_at_close < HEAD.len(), "closed after the whole head ({sent_at_close} bytes) was sent");
        trickle.abort();
        // Later clients are unaffected.
        let mut fresh = server.connect().await;
        let response = request(&mut fresh, "/").await.expect("a response");
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        assert!(server.is_running());
    })
    .await
    .expect("test bound");
}

/// 2. An idle keep-alive connection is closed after the idle timeout (counted from its last
/// response); a request in flight longer than the idle timeout is not cut; requests spaced by
/// less than the idle timeout share one connection.
#[tokio::test]
async fn idle_keep_alive_is_closed_but_requests_in_flight_are_not() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let idle_ms = 300;
        let header_ms = 5_000;
        let counters = Arc::new(Counters::default());
        let server = TestServer::start(router(counters.clone()), limits(header_ms, idle_ms, 64), ms(1_000)).await;

        // Idle after one exchange: closed ≈ idle_ms after the response.
        let mut idle = server.connect().await;
        let response = request(&mut idle, "/").await.expect("a response");
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        let responded = Instant::now();
        // Not before the idle timeout (timers never fire early), and by it: before the header
        // timer, the only other one that closes an idle connection, could have.
        let closed = closed_at(&mut idle, responded + ms(header_ms)).await.expect("idle connection not closed before the header timeout");
        let idle_for = closed - responded;
        assert!(idle_for >= ms(idle_ms - 50), "idle connection closed after {idle_for:?}, before {idle_ms} ms");

        // In flight for 3 × the idle timeout (a long poll): answered in full.
        let mut busy = server.connect().await;
        let asked = Instant::now();
        let response = request(&mut busy, "/sleep/900").await.expect("the slow request was cut");
        assert!(response.starts_with("HTTP/1.1 200") && response.ends_with("slept 900"), "{response}");
        assert!(asked.elapsed() >= ms(900));
        assert_eq!(counters.dropped.load(Ordering::SeqCst), 0);
        // The idle clock restarts at the response: requests 150 ms apart reuse the connection.
        for _ in 0..3 {
            tokio::time::sleep(ms(150)).await;
            let response = request(&mut busy, "/").await.expect("keep-alive reuse within the idle timeout");
            assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        }
        // And it is closed once idle again.
        let responded = Instant::now();
        closed_at(&mut busy, responded + ms(header_ms)).await.expect("not closed when idle again before the header timeout");
    })
    .await
    .expect("test bound");
}

/// 2b. hyper's header timer starts right after each response, so it also bounds a keep-alive
/// connection's silence: idle connections close after min(header, idle) timeout.
#[tokio::test]
async fn idle_keep_alive_is_also_bounded_by_the_header_timeout() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let (header_ms, idle_ms) = (300, 5_000);
        let server = TestServer::start(router(Default::default()), limits(header_ms, idle_ms, 64), ms(1_000)).await;
        let mut stream = server.connect().await;
        assert!(request(&mut stream, "/").await.is_some());
        let responded = Instant::now();
        // By the header timer: not before it, and before the idle timer could have.
        let closed = closed_at(&mut stream, responded + ms(idle_ms)).await.expect("not closed before the idle timeout");
        let silent = closed - responded;
        assert!(silent >= ms(header_ms - 50), "closed after {silent:?}, before the {header_ms} ms header timeout");
    })
    .await
    .expect("test bound");
}

/// 3a. With `max_connections = 8` and 8 idle connections open, a 9th client is queued, not
/// refused and not served, until one of the 8 closes; then it is served.
#[tokio::test]
async fn connection_cap_queues_the_next_client_until_one_closes() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let server = TestServer::start(router(Default::default()), limits(10_000, 10_000, 8), ms(1_000)).await;
        let mut open = Vec::new();
        for _ in 0..8 {
            let mut stream = server.connect().await;
            assert!(request(&mut stream, "/").await.is_some(), "one of the first 8 was not served");
            open.push(stream);
        }
        // The kernel completes the handshake (listen backlog), but the server does not accept.
        let mut ninth = server.connect().await;
        write_all(&ninth, REQUEST).await.unwrap();
        let early = tokio::time::timeout(ms(500), read_response(&mut ninth)).await;
        assert!(early.is_err(), "the 9th connection was served while 8 were open: {early:?}");
        assert!(server.is_running());

        // Once one closes it is served: within 5 s, half the 10 s timers that would otherwise
        // free a place.
        drop(open.remove(0));
        let response = tokio::time::timeout(ms(5_000), read_response(&mut ninth))
            .await
            .expect("the 9th connection was not served after one closed")
            .expect("the 9th connection was closed instead of served");
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        // The 7 others are still open and usable.
        for stream in &mut open {
            assert!(request(stream, "/").await.is_some());
        }
        assert!(server.is_running());
    })
    .await
    .expect("test bound");
}

/// 3b. 200 clients at once against `max_connections = 50`: exactly 50 are served, the server
/// holds exactly 50 connection sockets (the rest wait in the backlog, without a descriptor), the
/// process's descriptors stay bounded, all are released when the crowd leaves, and normal
/// requests succeed afterwards.
#[tokio::test]
async fn connection_cap_bounds_open_descriptors_under_a_crowd() {
    let _alone = FDS.write().unwrap_or_else(|e| e.into_inner());
    tokio::time::timeout(TEST_BOUND, async {
        let cap = 50;
        let crowd = 200;
        let server = TestServer::start(router(Default::default()), limits(10_000, 10_000, cap), ms(1_000)).await;
        let baseline = open_fds();

        let mut streams = Vec::new();
        for _ in 0..crowd {
            let stream = server.connect().await;
            write_all(&stream, REQUEST).await.unwrap();
            streams.push(stream);
        }
        // Every client reads its response concurrently; a served client hands its stream back
        // (still open), the others wait until they are dropped. The count is taken when `cap`
        // answers have come (however long a loaded machine takes), and 500 ms later no other.
        let (tx, mut answered) = tokio::sync::mpsc::unbounded_channel();
        let mut readers = tokio::task::JoinSet::new();
        for mut stream in streams {
            let tx = tx.clone();
            readers.spawn(async move {
                let ok = read_response(&mut stream).await.is_some();
                let _ = tx.send((ok, stream));
            });
        }
        drop(tx);
        let mut served = 0;
        let mut streams = Vec::new();
        let deadline = Instant::now() + ms(10_000);
        while served < cap {
            let Ok(Some((ok, stream))) = tokio::time::timeout_at(deadline, answered.recv()).await else { break };
            served += ok as usize;
            streams.push(stream);
        }
        let quiet_until = Instant::now() + ms(500);
        while let Ok(Some((ok, stream))) = tokio::time::timeout_at(quiet_until, answered.recv()).await {
            served += ok as usize;
            streams.push(stream);
        }
        let during = open_fds();
        let accepted = server_side_sockets(server.addr.port());
        assert_eq!(served, cap, "clients served while {crowd} were connected with a cap of {cap}");
        assert_eq!(accepted, cap, "server-side sockets open with {crowd} clients and a cap of {cap}");
        // `crowd` client sockets are ours; the server side may hold at most `cap` more (slack
        // for the runtimes of tests starting meanwhile; without the cap it would be 150 more).
        assert!(
            during <= baseline + crowd + cap + 40,
            "{during} fds open with {crowd} clients and a cap of {cap} (baseline {baseline})"
        );
        assert!(server.is_running());

        readers.abort_all();
        while readers.join_next().await.is_some() {}
        drop(streams);
        let settle = Instant::now() + ms(5_000);
        while server_side_sockets(server.addr.port()) > 0 && Instant::now() < settle {
            tokio::time::sleep(ms(50)).await;
        }
        let accepted = server_side_sockets(server.addr.port());
        assert_eq!(accepted, 0, "server-side sockets still open after the crowd left");
        let after = open_fds();
        assert!(after <= baseline + 40, "{after} fds still open after the crowd left (baseline {baseline})");
        let client = reqwest::Client::new();
        for _ in 0..20 {
            let response = client.get(server.url("/")).send().await.expect("a request after the crowd");
            assert_eq!(response.status(), 200);
            assert_eq!(response.text().await.unwrap(), "ok");
        }
        assert!(server.is_running());
    })
    .await
    .expect("test bound");
}

/// 4. Shutdown with 20 slow-header and 20 idle keep-alive connections, one request in flight that
/// ends within the grace and one that does not: the listener closes at once, slow and idle
/// connections close at once, the short request completes, the long one is dropped at the grace,
/// and `serve` returns within grace + margin.
#[tokio::test]
async fn shutdown_is_bounded_by_the_grace_with_slow_and_idle_clients() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let grace = ms(1_000);
        let counters = Arc::new(Counters::default());
        let mut server = TestServer::start(router(counters.clone()), limits(10_000, 10_000, 256), grace).await;
        let mut slow = Vec::new();
        for _ in 0..20 {
            let stream = server.connect().await;
            write_all(&stream, b"GET / HTTP/1.1\r\nHo").await.unwrap();
            slow.push(stream);
        }
        let mut idle = Vec::new();
        for _ in 0..20 {
            let mut stream = server.connect().await;
            assert!(request(&mut stream, "/").await.is_some());
            idle.push(stream);
        }
        let mut short = server.connect().await;
        write_all(&short, b"GET /sleep/600 HTTP/1.1\r\nHost: test\r\n\r\n").await.unwrap();
        let mut long = server.connect().await;
        write_all(&long, b"GET /sleep/5000 HTTP/1.1\r\nHost: test\r\n\r\n").await.unwrap();
        let ready = Instant::now() + ms(2_000);
        while counters.started.load(Ordering::SeqCst) < 2 && Instant::now() < ready {
            tokio::time::sleep(ms(10)).await;
        }
        assert_eq!(counters.started.load(Ordering::SeqCst), 2);

        let t0 = Instant::now();
        server.trigger_shutdown();
        let mut closers = tokio::task::JoinSet::new();
        for mut stream in slow.into_iter().chain(idle) {
            closers.spawn(async move { closed_at(&mut stream, t0 + ms(5_000)).await });
        }
        let short_reply = tokio::spawn(async move { read_response(&mut short).await });
        let long_reply = tokio::spawn(async move { read_response(&mut long).await });

        tokio::time::sleep(ms(100)).await;
        assert!(TcpStream::connect(server.addr).await.is_err(), "still accepting 100 ms after shutdown");

        let served = (&mut server.task).await.expect("serve panicked");
        let took = t0.elapsed();
        assert!(served.is_ok(), "{served:?}");
        // Not before the grace (timers never fire early). That it ended at the grace and not
        // at the long request's end is told by the handlers below: one finished, one dropped.
        assert!(took >= grace - ms(100), "serve returned after {took:?}, before the grace, with a request in flight");

        let mut last_closed = t0;
        while let Some(closed) = closers.join_next().await {
            let closed = closed.unwrap().expect("a slow or idle connection was not closed");
            last_closed = last_closed.max(closed);
        }

        let short = short_reply.await.unwrap().expect("the request within the grace got no response");
        assert!(short.starts_with("HTTP/1.1 200") && short.ends_with("slept 600"), "{short}");
        assert!(short.to_ascii_lowercase().contains("connection: close"), "keep-alive not disabled: {short}");
        assert_eq!(long_reply.await.unwrap(), None, "the request past the grace got a response");
        assert_eq!(counters.finished.load(Ordering::SeqCst), 1);
        assert_eq!(counters.dropped.load(Ordering::SeqCst), 1, "the handler past the grace outlived serve");
        // At once: every slow and idle connection closed before the grace ended (the long
        // handler's drop), not with it.
        let grace_ended = counters.dropped_at.lock().unwrap().expect("the handler past the grace was dropped");
        assert!(
            last_closed < grace_ended,
            "slow/idle connections were closed {:?} after shutdown, the grace ended {:?} after it",
            last_closed - t0,
            grace_ended - t0
        );
    })
    .await
    .expect("test bound");
}

/// 4b. Shutdown with only idle clients returns at once, not after the grace.
#[tokio::test]
async fn shutdown_with_only_idle_clients_does_not_wait_for_the_grace() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let grace = ms(5_000);
        let mut server = TestServer::start(router(Default::default()), limits(10_000, 10_000, 64), grace).await;
        let mut streams = Vec::new();
        for _ in 0..5 {
            let mut stream = server.connect().await;
            assert!(request(&mut stream, "/").await.is_some());
            streams.push(stream);
        }
        let slow = server.connect().await;
        write_all(&slow, b"GET / HT").await.unwrap();
        tokio::time::sleep(ms(50)).await;
        let t0 = Instant::now();
        server.trigger_shutdown();
        (&mut server.task).await.unwrap().unwrap();
        // Before the grace could have ended it (timers never fire early).
        assert!(t0.elapsed() < grace, "serve took {:?} with idle clients only (grace {grace:?})", t0.elapsed());
    })
    .await
    .expect("test bound");
}

/// 5. An SSE stream lasting 3 × the idle timeout arrives whole, event by event; once it ends,
/// the connection is idle and the idle timeout (not the longer header timeout) closes it.
#[tokio::test]
async fn sse_stream_is_not_cut_by_the_idle_timeout() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let (header_ms, idle_ms) = (5_000, 300);
        let server = TestServer::start(router(Default::default()), limits(header_ms, idle_ms, 64), ms(1_000)).await;

        // A real client, event by event.
        let started = Instant::now();
        let mut response = reqwest::get(server.url("/sse/9/100")).await.unwrap();
        assert_eq!(response.status(), 200);
        assert_eq!(response.headers()["content-type"], "text/event-stream");
        let mut text = String::new();
        let mut chunks = 0;
        while let Some(chunk) = response.chunk().await.expect("stream cut") {
            chunks += 1;
            text.push_str(std::str::from_utf8(&chunk).unwrap());
        }
        assert!(started.elapsed() >= ms(900));
        let events: Vec<&str> = text.lines().filter(|l| l.starts_with("data:")).collect();
        assert_eq!(events, (0..9).map(|i| format!("data: tick {i}")).collect::<Vec<_>>());
        assert!(chunks >= 5, "events were not streamed ({chunks} chunks)");

        // Raw: the stream's end makes the connection idle again.
        let mut raw = server.connect().await;
        write_all(&raw, b"GET /sse/6/100 HTTP/1.1\r\nHost: test\r\n\r\n").await.unwrap();
        let mut buf = Vec::new();
        let mut chunk = [0u8; 1024];
        while !buf.ends_with(b"0\r\n\r\n") {
            let n = tokio::time::timeout(ms(2_000), read_some(&raw, &mut chunk)).await.expect("stream stalled").unwrap();
            assert!(n > 0, "stream cut: {}", String::from_utf8_lossy(&buf));
            buf.extend_from_slice(&chunk[..n]);
        }
        assert_eq!(String::from_utf8_lossy(&buf).matches("data: tick").count(), 6);
        let ended = Instant::now();
        // By the idle timer: before the header timer could have closed it.
        closed_at(&mut raw, ended + ms(header_ms)).await.expect("not closed before the header timeout after the stream ended");
    })
    .await
    .expect("test bound");
}

/// 6. Handlers extract `ConnectInfo<SocketAddr>`: the client's own address.
#[tokio::test]
async fn connect_info_is_the_peer_address() {
    let _fds = shared();
    tokio::time::timeout(TEST_BOUND, async {
        let server = TestServer::start(router(Default::default()), ConnectionLimits::default(), ms(1_000)).await;
        let mut stream = server.connect().await;
        let local = stream.local_addr().unwrap();
        let response = request(&mut stream, "/peer").await.expect("a response");
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        let body = response.rsplit("\r\n\r\n").next().unwrap();
        assert_eq!(body.parse::<SocketAddr>().unwrap(), local);

        let body = reqwest::get(server.url("/peer")).await.unwrap().text().await.unwrap();
        let peer: SocketAddr = body.parse().unwrap();
        assert!(peer.ip().is_loopback() && peer.port() != server.addr.port(), "{peer}");
    })
    .await
    .expect("test bound");
}

/// A `MakeWriter` collecting log lines.
#[derive(Clone, Default)]
struct Captured(Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Set this process's `RLIMIT_NOFILE` soft limit (with `prlimit`, to avoid a libc dependency).
fn set_open_files_limit(soft: u64, hard: u64) {
    let status = std::process::Command::new("prlimit")
        .arg(format!("--pid={}", std::process::id()))
        .arg(format!("--nofile={soft}:{hard}"))
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .status()
        .expect("run prlimit");
    assert!(status.success(), "prlimit failed");
}

/// The highest descriptor number open in this process.
fn max_fd() -> i32 {
    std::fs::read_dir("/proc/self/fd")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok())
        .max()
        .unwrap()
}

fn open_files_limit() -> (u64, u64) {
    let limits = std::fs::read_to_string("/proc/self/limits").unwrap();
    let line = limits.lines().find(|l| l.starts_with("Max open files")).unwrap();
    let mut values = line["Max open files".len()..].split_whitespace().map(|v| v.parse().unwrap());
    (values.next().unwrap(), values.next().unwrap())
}

/// 3c. Out of descriptors (`EMFILE`, the "accept error: Too many open files" of the issue):
/// `accept` fails, the server logs one WARN per second, pauses between attempts instead of
/// spinning, stays up, and serves the waiting clients once descriptors are free again.
///
/// The descriptor limit is process-wide, so the scenario runs in a child process (this test
/// binary again, running only [`accept_errors_child`]), away from the other tests' sockets.
#[test]
fn accept_errors_are_rate_limited_and_recovered_from() {
    if std::process::Command::new("prlimit").arg("--version").output().is_err() {
        eprintln!("skipped: no prlimit");
        return;
    }
    let _fds = shared();
    let output = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "accept_errors_child", "--ignored", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, "1")
        .output()
        .expect("run the child test");
    let report = format!(
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(output.status.success(), "child failed:\n{report}");
    assert!(report.contains("1 passed"), "the child test did not run:\n{report}");
}

/// Set for the child process of [`accept_errors_are_rate_limited_and_recovered_from`].
const CHILD_ENV: &str = "ISAC_CONNECTIONS_EMFILE_CHILD";

#[tokio::test]
#[ignore = "run by accept_errors_are_rate_limited_and_recovered_from in a child process"]
async fn accept_errors_child() {
    if std::env::var_os(CHILD_ENV).is_none() {
        eprintln!("skipped: only meaningful alone in its own process");
        return;
    }
    let logs = Captured::default();
    let writer = logs.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::WARN)
        .with_ansi(false)
        .with_writer(move || writer.clone())
        .finish();
    // The test runtime is single-threaded: the server logs on this thread.
    let _log = tracing::subscriber::set_default(subscriber);
    let (soft, hard) = open_files_limit();
    // Restores the limit even if an assertion fails (after the spares were dropped).
    struct Restore(u64, u64);
    impl Drop for Restore {
        fn drop(&mut self) {
            set_open_files_limit(self.0, self.1);
        }
    }
    let _restore = Restore(soft, hard);
    tokio::time::timeout(TEST_BOUND, async {
        let server = TestServer::start(router(Default::default()), limits(10_000, 10_000, 64), ms(1_000)).await;
        let mut fresh = server.connect().await;
        assert!(request(&mut fresh, "/").await.is_some());

        // Without yielding to the server (blocking std calls): two clients queue in the backlog,
        // every descriptor number below the new limit is taken (new descriptors take the lowest
        // free number), with 16 spares to give back later.
        let waiting: Vec<std::net::TcpStream> = (0..2)
            .map(|_| {
                let mut stream = std::net::TcpStream::connect(server.addr).unwrap();
                std::io::Write::write_all(&mut stream, REQUEST).unwrap();
                stream
            })
            .collect();
        let highest = max_fd();
        let mut spares = Vec::new();
        loop {
            let file = std::fs::File::open("/dev/null").unwrap();
            let fd = std::os::fd::AsRawFd::as_raw_fd(&file);
            spares.push(file);
            if fd >= highest + 16 {
                break;
            }
        }
        set_open_files_limit(max_fd() as u64 + 1, hard);
        tokio::time::sleep(ms(1_500)).await;
        assert!(server.is_running(), "the server stopped on EMFILE");

        // Restore: free the spares first so that `prlimit` can be spawned.
        drop(spares);
        set_open_files_limit(soft, hard);
        let text = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
        eprintln!("{text}");
        let warnings: Vec<&str> = text.lines().filter(|l| l.contains("accept error")).collect();
        assert!(
            (1..=2).contains(&warnings.len()),
            "{} accept-error warnings in 1.5 s:\n{text}",
            warnings.len()
        );
        assert!(warnings[0].contains("Too many open files"), "{}", warnings[0]);
        if let Some(second) = warnings.get(1) {
            let suppressed: u64 = second.split("suppressed=").nth(1).unwrap().trim().parse().unwrap();
            assert!((3..=30).contains(&suppressed), "{suppressed} attempts in ~1 s: {second}");
        }

        for stream in waiting {
            stream.set_nonblocking(true).unwrap();
            let mut stream = TcpStream::from_std(stream).unwrap();
            let response = tokio::time::timeout(ms(2_000), read_response(&mut stream))
                .await
                .expect("a waiting client was not served after the descriptors came back")
                .expect("a waiting client was closed unserved");
            assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        }
        let response = reqwest::get(server.url("/")).await.unwrap();
        assert_eq!(response.status(), 200);
    })
    .await
    .expect("test bound");
}
