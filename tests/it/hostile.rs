//! Hostile input: random and mutated scenario documents never panic and always get a clear
//! refusal naming the field — at the JSON layer (`parse_scenario`) and over HTTP (400/413/422,
//! never 5xx). Every loop is bounded in count; the server is on loopback only.

use std::time::Duration;

use isac_uav::model::{paper_preset, parse_scenario, ScenarioError};
use proptest::prelude::*;
use serde_json::{json, Value};

/// Leaf paths of the expanded preset, e.g. `["uav", "tx_antennas"]`.
fn leaf_paths(v: &Value, prefix: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match v {
        Value::Object(map) => {
            for (k, child) in map {
                prefix.push(k.clone());
                leaf_paths(child, prefix, out);
                prefix.pop();
            }
        }
        _ => out.push(prefix.clone()),
    }
}

fn preset_value() -> Value {
    serde_json::to_value(paper_preset()).unwrap()
}

fn preset_leaves() -> Vec<Vec<String>> {
    let mut out = Vec::new();
    leaf_paths(&preset_value(), &mut Vec::new(), &mut out);
    out
}

/// Replacement values: wrong types, huge and tiny numbers, negatives, long strings, nesting.
fn arb_hostile_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(null)),
        Just(json!(true)),
        Just(json!(-1)),
        Just(json!(0)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(5e-324)),
        Just(json!(u64::MAX)),
        Just(json!(i64::MIN)),
        Just(json!("16")),
        Just(json!("x".repeat(1 << 20))),
        Just(json!([])),
        Just(json!([1, 2, 3])),
        Just(json!({"nested": {"deeper": [1]}})),
        any::<f64>().prop_filter("finite", |x| x.is_finite()).prop_map(|x| json!(x)),
        any::<i64>().prop_map(|x| json!(x)),
        "[a-z_]{0,12}".prop_map(|s| json!(s)),
    ]
}

fn set_path(doc: &mut Value, path: &[String], value: Value) {
    let mut cur = doc;
    for key in &path[..path.len() - 1] {
        cur = cur.get_mut(key).expect("path exists");
    }
    cur[path.last().unwrap()] = value;
}

/// A refusal must name where: every validation error carries a non-empty path unless the
/// document itself is at fault.
fn assert_refusal_names_field(text: &str, mutated: &[String]) {
    match parse_scenario(text) {
        Ok(sc) => {
            // Accepted: then it must be valid under the same rules again.
            assert!(sc.validate().is_ok());
        }
        Err(ScenarioError::Malformed(m)) => assert!(!m.is_empty()),
        Err(ScenarioError::Invalid(errs)) => {
            assert!(!errs.is_empty());
            let top = &mutated[0];
            assert!(
                errs.iter().all(|e| !e.message.is_empty()) && errs.iter().any(|e| e.path.starts_with(top.as_str())),
                "mutation of {mutated:?} refused without naming it: {errs:?}"
            );
        }
    }
}

proptest! {
    #![proptest_config(crate::helpers::seeded::proptest_config(400))]

    /// One leaf of the preset replaced by a hostile value.
    #[test]
    fn mutated_preset_never_panics_and_names_the_field(idx in any::<prop::sample::Index>(), value in arb_hostile_value()) {
        let leaves = preset_leaves();
        let path = idx.get(&leaves).clone();
        let mut doc = preset_value();
        set_path(&mut doc, &path, value);
        assert_refusal_names_field(&doc.to_string(), &path);
    }

    /// An unknown key added anywhere is an error at that place.
    #[test]
    fn unknown_keys_are_errors_where_they_are(idx in any::<prop::sample::Index>(), key in "[a-z]{1,10}") {
        let leaves = preset_leaves();
        let path = idx.get(&leaves);
        let mut doc = preset_value();
        let section = &path[..path.len().saturating_sub(1)];
        let mut cur = &mut doc;
        for k in section {
            cur = cur.get_mut(k).unwrap();
        }
        let key = format!("zz_{key}");
        cur[&key] = json!(1);
        match parse_scenario(&doc.to_string()) {
            Err(ScenarioError::Invalid(errs)) => {
                prop_assert!(errs[0].message.contains(&key), "{:?}", errs);
            }
            other => prop_assert!(false, "unknown key accepted: {:?}", other.map(|_| ())),
        }
    }

    /// Arbitrary bytes and arbitrary JSON never panic the parser.
    #[test]
    fn arbitrary_text_never_panics(text in ".{0,200}") {
        let _ = parse_scenario(&text);
    }
}

#[test]
fn deep_nesting_and_huge_documents_are_refused_cleanly() {
    let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
    assert!(matches!(parse_scenario(&deep), Err(ScenarioError::Malformed(_))));
    let deep_obj = format!(r#"{{"uav":{}1{}}}"#, r#"{"a":"#.repeat(10_000), "}".repeat(10_000));
    assert!(parse_scenario(&deep_obj).is_err());
    let long_key = format!(r#"{{"{}":1}}"#, "k".repeat(1 << 20));
    assert!(matches!(parse_scenario(&long_key), Err(ScenarioError::Invalid(_))));
    assert!(matches!(parse_scenario("[1,2,3]"), Err(ScenarioError::Invalid(_))));
    assert!(matches!(parse_scenario("null"), Err(ScenarioError::Invalid(_))));
    assert!(matches!(parse_scenario(""), Err(ScenarioError::Malformed(_))));
}

/// The same mutations over HTTP: only 202, 400, 413, 415 or 422 come back, never a 5xx, and
/// every 4xx is problem+json.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_answers_hostile_bodies_without_5xx() {
    use isac_uav::service::{self, Config};
    let server = service::spawn(Config {
        addr: "127.0.0.1:0".into(),
        workers: 1,
        queue_capacity: 4,
        max_body_bytes: 64 * 1024,
        ..Config::default()
    })
    .await
    .expect("server starts");
    let base = server.url();
    let client = reqwest::Client::builder().timeout(Duration::from_secs(20)).build().unwrap();
    let leaves = preset_leaves();
    let hostile = [
        json!(-1),
        json!(0),
        json!(1e308),
        json!("16"),
        json!([]),
        json!({"x": 1}),
        json!(null),
        json!(u64::MAX),
    ];
    let mut bodies: Vec<(String, &'static str)> = Vec::new();
    for (i, path) in leaves.iter().enumerate() {
        let mut doc = preset_value();
        set_path(&mut doc, path, hostile[i % hostile.len()].clone());
        // Keep valid ones cheap if they get through: the validate route never solves.
        bodies.push((doc.to_string(), "application/json"));
    }
    bodies.push(("{\"uav\":".into(), "application/json"));
    bodies.push(("[".repeat(200_000), "application/json"));
    bodies.push(("x".repeat(200_000), "application/json"));
    bodies.push(("{}".into(), "text/plain"));
    bodies.push(("\u{0}\u{1}\u{2}".into(), "application/json"));
    for (body, ctype) in &bodies {
        let resp = client
            .post(format!("{base}/v1/scenarios/validate"))
            .header("content-type", *ctype)
            .body(body.clone())
            .send()
            .await
            .unwrap();
        let status = resp.status().as_u16();
        assert!([200, 400, 413, 415, 422].contains(&status), "status {status} for {}", &body[..body.len().min(120)]);
        if status >= 400 {
            let ct = resp.headers()["content-type"].to_str().unwrap().to_string();
            assert!(ct.starts_with("application/problem+json"), "{ct}");
            let problem: serde_json::Value = resp.json().await.unwrap();
            assert_eq!(problem["status"], status);
            if status == 422 {
                let errs = problem["errors"].as_array().expect("422 lists errors");
                assert!(!errs.is_empty() && errs.iter().all(|e| e["path"].is_string() && e["message"].is_string()));
            }
        }
    }
    // Hostile bodies on the job route too: refused, nothing queued.
    for (body, ctype) in bodies.iter().take(20) {
        let resp = client.post(format!("{base}/v1/jobs")).header("content-type", *ctype).body(body.clone()).send().await.unwrap();
        let status = resp.status().as_u16();
        assert!(status < 500, "status {status} on /v1/jobs");
        if status == 202 {
            let job: serde_json::Value = resp.json().await.unwrap();
            let id = job["id"].as_str().unwrap();
            client.delete(format!("{base}/v1/jobs/{id}")).send().await.unwrap();
        }
    }
    server.shutdown().await;
}

/// A body over the limit gets its 413 before the server reads the rest, so the server closes the
/// connection after the response. The 413 must say so (`connection: close`), and the close must
/// not reset the connection under the response: a pooled client that was told nothing sent its
/// next request on the closing connection and got hyper's `IncompleteMessage` in about 1 of 6
/// such pairs. Thirty pairs on one pooled client: every 413 arrives, says `close`, and every
/// request after it is answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_over_the_limit_closes_its_connection_cleanly() {
    use isac_uav::service::{self, Config};
    let server = service::spawn(Config { addr: "127.0.0.1:0".into(), workers: 1, max_body_bytes: 64 * 1024, ..Config::default() })
        .await
        .expect("server starts");
    let url = format!("{}/v1/scenarios/validate", server.url());
    let client = reqwest::Client::builder().timeout(Duration::from_secs(20)).build().unwrap();
    let oversized = format!("{{\"pad\":\"{}\"}}", "x".repeat(200_000));
    for pair in 0..30 {
        let resp = client.post(&url).header("content-type", "application/json").body(oversized.clone()).send().await;
        let resp = resp.unwrap_or_else(|e| panic!("pair {pair}: the oversized request got no response: {e:?}"));
        assert_eq!(resp.status().as_u16(), 413, "pair {pair}");
        assert_eq!(resp.headers().get("connection").and_then(|v| v.to_str().ok()), Some("close"), "pair {pair}");
        let next = client.post(&url).header("content-type", "application/json").body("{}").send().await;
        let next = next.unwrap_or_else(|e| panic!("pair {pair}: the request after the 413 got no response: {e:?}"));
        assert_eq!(next.status().as_u16(), 200, "pair {pair}");
        assert!(next.headers().get("connection").is_none_or(|v| v != "close"), "a body read to its end keeps the connection");
    }
    server.shutdown().await;
}

/// A connection from `ip` (any 127.x.y.z is loopback on Linux: each address is another client).
async fn connect_from(ip: &str, server: std::net::SocketAddr) -> tokio::net::TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(format!("{ip}:0").parse().unwrap()).unwrap();
    socket.connect(server).await.unwrap()
}

/// What a connection answers first (its status line), within `limit`; None if it answered
/// nothing in time.
async fn first_answer(stream: &mut tokio::net::TcpStream, limit: Duration) -> Option<String> {
    use tokio::io::AsyncReadExt;
    let mut buf = vec![0u8; 4096];
    match tokio::time::timeout(limit, stream.read(&mut buf)).await {
        Ok(Ok(n)) if n > 0 => Some(String::from_utf8_lossy(&buf[..n]).to_string()),
        _ => None,
    }
}

/// Issue 30, finding 1: a complete header with `Content-Length: 4000000`, then one byte a
/// second, held its connection for good; with `--max-connections 16`, 16 such clients blocked
/// every other client. Now one client (one address) holds at most `--max-client-connections`
/// connections (the next get a 429 and are closed at once), and a body below `--min-body-rate`
/// (after its grace) or past `--body-timeout-s` gets a 408 and its connection is closed. While
/// the attacker holds its whole share of slow connections, another client's p99 on `/healthz`
/// and `GET /v1/jobs/{id}` stays under 100 ms.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_bodies_get_408_and_one_client_cannot_take_every_connection() {
    use isac_uav::service::{self, Config};
    use tokio::io::AsyncWriteExt;
    const SHARE: usize = 4;
    let server = service::spawn(Config {
        addr: "127.0.0.1:0".into(),
        workers: 1,
        max_connections: 16,
        max_client_connections: SHARE,
        body_timeout: Duration::from_secs(4),
        ..Config::default()
    })
    .await
    .expect("server starts");
    let base = server.url();
    let addr = server.addr;
    let client = reqwest::Client::builder().timeout(Duration::from_secs(5)).build().unwrap();
    let id = crate::helpers::jobs::submit_ok(&client, &base, &crate::helpers::jobs::small()).await;

    // The attacker, 127.0.0.2: 20 connections, each a complete header announcing 4 MB.
    let head = format!(
        "POST /v1/jobs HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/json\r\ncontent-length: 4000000\r\n\r\n{{"
    );
    let mut held = Vec::new();
    let mut refused = 0;
    for _ in 0..20 {
        let mut s = connect_from("127.0.0.2", addr).await;
        // Over its share, the server answers at once (a 429) and closes.
        match first_answer(&mut s, Duration::from_millis(300)).await {
            Some(answer) => {
                assert!(answer.starts_with("HTTP/1.1 429"), "{answer}");
                assert!(answer.contains("too-many-connections"), "{answer}");
                refused += 1;
            }
            None => {
                s.write_all(head.as_bytes()).await.unwrap();
                held.push(s);
            }
        }
    }
    assert_eq!((held.len(), refused), (SHARE, 20 - SHARE), "one client holds its share, no more");
    let started = std::time::Instant::now();
    // One byte a second on every held connection, while another client measures.
    let trickle = tokio::spawn(async move {
        for _ in 0..3 {
            for s in held.iter_mut() {
                let _ = s.write_all(b" ").await;
            }
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
        held
    });
    let mut latencies = Vec::new();
    for i in 0..200 {
        let url = if i % 2 == 0 { format!("{base}/healthz") } else { format!("{base}/v1/jobs/{id}") };
        let t = std::time::Instant::now();
        let resp = client.get(url).send().await.unwrap();
        assert_eq!(resp.status().as_u16(), 200);
        let _ = resp.bytes().await.unwrap();
        latencies.push(t.elapsed());
    }
    latencies.sort();
    let p99 = latencies[latencies.len() * 99 / 100];
    println!("p99 of /healthz and GET /v1/jobs/{{id}} beside {SHARE} slow bodies: {p99:?}");
    assert!(p99 < Duration::from_millis(100), "p99 {p99:?} (max {:?})", latencies.last());

    // Each slow body: a 408 problem once it falls below the minimum rate (2 s grace), and the
    // connection closes.
    let mut held = trickle.await.unwrap();
    for s in held.iter_mut() {
        let answer = first_answer(s, Duration::from_secs(6)).await.expect("a 408 for the slow body");
        assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
        assert!(answer.to_ascii_lowercase().contains("connection: close"), "{answer}");
        assert!(answer.contains("--min-body-rate"), "{answer}");
    }
    assert!(started.elapsed() < Duration::from_secs(8), "cut in {:?}", started.elapsed());
    drop(held);

    // A body fast enough for the rate but never complete: a 408 at the whole-body deadline.
    let mut s = connect_from("127.0.0.3", addr).await;
    s.write_all(head.as_bytes()).await.unwrap();
    let t = std::time::Instant::now();
    let answer = loop {
        let _ = s.write_all(&[b' '; 8192]).await;
        if let Some(a) = first_answer(&mut s, Duration::from_millis(500)).await {
            break a;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "no answer at the body deadline");
    };
    assert!(answer.starts_with("HTTP/1.1 408") && answer.contains("--body-timeout-s"), "{answer}");
    assert!(t.elapsed() >= Duration::from_secs(3), "cut at {:?}, before the deadline", t.elapsed());

    // The attacker's places are free again: a fresh connection from it is served.
    let mut s = connect_from("127.0.0.2", addr).await;
    s.write_all(format!("GET /healthz HTTP/1.1\r\nhost: {addr}\r\n\r\n").as_bytes()).await.unwrap();
    let answer = first_answer(&mut s, Duration::from_secs(5)).await.unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    server.shutdown().await;
}

/// Issue 30, finding 6: with two `Authorization` headers the first one counted. Now the request
/// is a 400, whichever header holds the right key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_authorization_headers_are_a_400() {
    use isac_uav::service::{self, Config};
    let key = "0123456789abcdef0123456789abcdef";
    let server = service::spawn(Config { addr: "127.0.0.1:0".into(), workers: 1, api_key: Some(key.into()), ..Config::default() })
        .await
        .expect("server starts");
    let client = reqwest::Client::new();
    let url = format!("{}/v1/jobs", server.url());
    for (first, second) in [(key, "wrong"), ("wrong", key), (key, key)] {
        let resp = client
            .get(&url)
            .header("authorization", format!("Bearer {first}"))
            .header("authorization", format!("Bearer {second}"))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status().as_u16(), 400);
        assert!(resp.headers()["content-type"].to_str().unwrap().starts_with("application/problem+json"));
    }
    let one = client.get(&url).header("authorization", format!("Bearer {key}")).send().await.unwrap();
    assert_eq!(one.status().as_u16(), 200);
    server.shutdown().await;
}

/// Behind a trusted proxy every connection comes from the proxy, so the per-client cap counts
/// the requests in flight of each `X-Forwarded-For` address: one forwarded client holding its
/// share of slow bodies gets a 429 `too-many-connections` for the next request (its connection
/// stays open: it is the proxy's), another forwarded client is served, and the places come
/// free when the slow requests end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn behind_a_trusted_proxy_the_cap_counts_each_forwarded_client() {
    use isac_uav::service::{self, Config};
    use tokio::io::AsyncWriteExt;
    const SHARE: usize = 2;
    let server = service::spawn(Config {
        addr: "127.0.0.1:0".into(),
        workers: 1,
        trust_forwarded_for: true,
        max_client_connections: SHARE,
        // The held bodies stay in flight until the test drops them.
        min_body_rate: 0,
        body_timeout: Duration::from_secs(20),
        ..Config::default()
    })
    .await
    .expect("server starts");
    let addr = server.addr;
    let base = server.url();
    let client = reqwest::Client::builder().timeout(Duration::from_secs(5)).build().unwrap();
    let head = format!(
        "POST /v1/jobs HTTP/1.1\r\nhost: {addr}\r\nx-forwarded-for: 203.0.113.7, 10.0.0.1\r\ncontent-type: application/json\r\ncontent-length: 4000000\r\n\r\n{{"
    );
    let mut held = Vec::new();
    for _ in 0..SHARE {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(head.as_bytes()).await.unwrap();
        held.push(s);
    }
    let get = |xff: &'static str| client.get(format!("{base}/healthz")).header("x-forwarded-for", xff).send();
    // Bounded: the held requests reach the router within a few polls.
    let t = std::time::Instant::now();
    let refused = loop {
        let resp = get("203.0.113.7").await.unwrap();
        if resp.status().as_u16() == 429 {
            break resp;
        }
        if t.elapsed() >= Duration::from_secs(5) {
            // What the held requests were answered, if anything: the reason their places went.
            let mut answers = Vec::new();
            for s in &mut held {
                let mut buf = vec![0u8; 512];
                let n = tokio::time::timeout(Duration::from_millis(200), tokio::io::AsyncReadExt::read(s, &mut buf)).await;
                answers.push(match n {
                    Ok(Ok(n)) => String::from_utf8_lossy(&buf[..n]).into_owned(),
                    Ok(Err(e)) => format!("read error {e}"),
                    Err(_) => "nothing (still in flight)".into(),
                });
            }
            panic!("the forwarded client's share was never full; the held requests got: {answers:?}");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(refused.headers()["content-type"], "application/problem+json");
    assert!(refused.headers().contains_key("retry-after"));
    let p: Value = refused.json().await.unwrap();
    assert!(p["type"].as_str().unwrap().ends_with("too-many-connections"), "{p}");
    assert_eq!(get("203.0.113.8").await.unwrap().status().as_u16(), 200, "another forwarded client is served");
    drop(held);
    let t = std::time::Instant::now();
    while get("203.0.113.7").await.unwrap().status().as_u16() != 200 {
        assert!(t.elapsed() < Duration::from_secs(5), "the forwarded client's places never came free");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.shutdown().await;
}
