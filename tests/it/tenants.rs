//! Tenants (issue 30, finding 6): several API keys from a keys file, each a tenant. A property
//! test drives random sequences of requests by two tenants against one real server on loopback
//! and checks, after every step, that nothing of one tenant is read, cancelled or listed by the
//! other (another tenant's job or sweep is a 404, never a 403), that idempotency keys are per
//! tenant, and that an operator's key (`admin`) sees both. Also: `--api-key` as the default
//! tenant, rows from before tenants, SIGHUP reloading the file, and malformed files.

use std::collections::{HashMap, HashSet};
use std::io::Write as _;
use std::time::Duration;

use isac_uav::service::auth::hash_key_line;
use isac_uav::service::{self, Config};
use proptest::prelude::*;
use proptest::test_runner::TestRunner;
use reqwest::{Client, StatusCode};
use serde_json::{json, Value};

use crate::helpers::TempDir;

const KEY_A: &str = "tenant-a-0123456789abcdef0123456789";
const KEY_B: &str = "tenant-b-0123456789abcdef0123456789";
const KEY_OPS: &str = "operator-0123456789abcdef0123456789";
const KEY_LEGACY: &str = "legacy-key-0123456789abcdef012345678";

/// A keys file in a temp dir of its own (removed with it).
struct KeysFile {
    path: std::path::PathBuf,
    _dir: TempDir,
}

fn keys_file(lines: &[String]) -> KeysFile {
    let dir = TempDir::new("tenants-keys");
    let path = dir.join("keys");
    let mut file = std::fs::File::create(&path).unwrap();
    for l in lines {
        writeln!(file, "{l}").unwrap();
    }
    KeysFile { path, _dir: dir }
}

fn standard_keys() -> KeysFile {
    keys_file(&[
        "# two tenants and an operator".to_string(),
        hash_key_line("lab-a", KEY_A, false).unwrap(),
        hash_key_line("lab-b", KEY_B, false).unwrap(),
        hash_key_line("ops", KEY_OPS, true).unwrap(),
    ])
}

fn scenario() -> Value {
    json!({"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false}})
}

fn sweep_body() -> Value {
    json!({"base": scenario(), "parameter": "sensing.min_rate_bps_hz", "values": [5, 10], "algorithms": ["straight"]})
}

struct Api {
    c: Client,
    base: String,
}

impl Api {
    fn req(&self, method: reqwest::Method, path: &str, key: &str) -> reqwest::RequestBuilder {
        self.c.request(method, format!("{}{path}", self.base)).bearer_auth(key)
    }
}

/// One request of the property test, by tenant `who` (0 = A, 1 = B); `pick` chooses among the
/// jobs or sweeps that exist, whoever owns them.
#[derive(Debug, Clone)]
enum Op {
    Submit { who: usize, idem: Option<u8> },
    Get { who: usize, pick: usize },
    Result { who: usize, pick: usize },
    Events { who: usize, pick: usize },
    Cancel { who: usize, pick: usize },
    List { who: usize },
    ListSweepPoints { who: usize, pick: usize },
    SubmitSweep { who: usize },
    GetSweep { who: usize, pick: usize },
    CancelSweep { who: usize, pick: usize },
    ListSweeps { who: usize },
}

fn arb_op() -> impl Strategy<Value = Op> {
    let who = 0..2usize;
    let pick = any::<usize>();
    prop_oneof![
        3 => (who.clone(), prop::option::of(0..3u8)).prop_map(|(who, idem)| Op::Submit { who, idem }),
        3 => (who.clone(), pick).prop_map(|(who, pick)| Op::Get { who, pick }),
        1 => (who.clone(), pick).prop_map(|(who, pick)| Op::Result { who, pick }),
        1 => (who.clone(), pick).prop_map(|(who, pick)| Op::Events { who, pick }),
        2 => (who.clone(), pick).prop_map(|(who, pick)| Op::Cancel { who, pick }),
        2 => who.clone().prop_map(|who| Op::List { who }),
        1 => (who.clone(), pick).prop_map(|(who, pick)| Op::ListSweepPoints { who, pick }),
        1 => who.clone().prop_map(|who| Op::SubmitSweep { who }),
        1 => (who.clone(), pick).prop_map(|(who, pick)| Op::GetSweep { who, pick }),
        1 => (who.clone(), pick).prop_map(|(who, pick)| Op::CancelSweep { who, pick }),
        1 => who.prop_map(|who| Op::ListSweeps { who }),
    ]
}

/// Who owns what, as the test made it.
#[derive(Default)]
struct Model {
    jobs: Vec<(String, usize)>,
    sweeps: Vec<(String, usize)>,
    /// (tenant, idempotency key) → the job it made.
    idem: HashMap<(usize, u8), String>,
    /// Jobs and sweeps their owner asked to cancel: no other may end up cancelled.
    cancelled: HashSet<String>,
}

impl Model {
    /// A record its owner read: cancelled (or asked to be) only if the owner cancelled it.
    fn check_not_cancelled_by_another(&self, id: &str, record: &Value) -> Result<(), TestCaseError> {
        let cancelled = record["state"] == "cancelled" || record["cancel_requested"] == true;
        prop_assert!(!cancelled || self.cancelled.contains(id), "{} was cancelled, not by its owner: {}", id, record);
        Ok(())
    }
}

const KEYS: [&str; 2] = [KEY_A, KEY_B];

async fn ids_of(resp: reqwest::Response, field: &str) -> Vec<String> {
    assert_eq!(resp.status(), StatusCode::OK);
    let v: Value = resp.json().await.unwrap();
    v[field].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap().to_string()).collect()
}

async fn apply(api: &Api, model: &mut Model, op: &Op) -> Result<(), TestCaseError> {
    use reqwest::Method as M;
    // Another tenant's job or sweep: 404 problem, never 403 (the id says nothing).
    async fn expect(resp: reqwest::Response, own: bool, ok: &[u16], what: &str) -> Result<Value, TestCaseError> {
        let status = resp.status().as_u16();
        let body: Value = resp.json().await.unwrap_or(Value::Null);
        if own {
            prop_assert!(ok.contains(&status), "{what}: {status} {body}");
        } else {
            prop_assert_eq!(status, 404, "{}: another tenant's is a 404: {}", what, body);
            prop_assert!(body["type"].as_str().unwrap_or("").ends_with("not-found"), "{what}: {body}");
        }
        Ok(body)
    }
    match op.clone() {
        Op::Submit { who, idem } => {
            let mut r = api.req(M::POST, "/v1/jobs", KEYS[who]).json(&scenario());
            if let Some(k) = idem {
                r = r.header("idempotency-key", format!("shared-key-{k}"));
            }
            let resp = r.send().await.unwrap();
            let status = resp.status().as_u16();
            prop_assert!(status == 202 || status == 200, "submit: {status}");
            let v: Value = resp.json().await.unwrap();
            let id = v["id"].as_str().unwrap().to_string();
            match idem {
                Some(k) => match model.idem.get(&(who, k)) {
                    // The same key of the same tenant replays its own job; the other tenant's
                    // use of the key made another job.
                    Some(prev) => prop_assert_eq!(&id, prev),
                    None => {
                        prop_assert_eq!(status, 202);
                        prop_assert!(model.jobs.iter().all(|(j, _)| *j != id), "a key of the other tenant replayed its job");
                        model.idem.insert((who, k), id.clone());
                        model.jobs.push((id, who));
                    }
                },
                None => model.jobs.push((id, who)),
            }
        }
        Op::Get { who, pick } | Op::Result { who, pick } | Op::Events { who, pick } | Op::Cancel { who, pick }
            if !model.jobs.is_empty() =>
        {
            let (id, owner) = model.jobs[pick % model.jobs.len()].clone();
            let own = owner == who;
            match op {
                Op::Get { .. } => {
                    let body = expect(api.req(M::GET, &format!("/v1/jobs/{id}"), KEYS[who]).send().await.unwrap(), own, &[200], "get").await?;
                    if own {
                        prop_assert_eq!(body["id"].as_str(), Some(id.as_str()));
                        model.check_not_cancelled_by_another(&id, &body)?;
                    }
                }
                Op::Result { .. } => {
                    expect(api.req(M::GET, &format!("/v1/jobs/{id}/result"), KEYS[who]).send().await.unwrap(), own, &[200, 409], "result").await?;
                }
                Op::Events { .. } => {
                    // A job still queued streams forever: only the status line is read.
                    let resp = api.req(M::GET, &format!("/v1/jobs/{id}/events"), KEYS[who]).send().await.unwrap();
                    if own {
                        prop_assert_eq!(resp.status().as_u16(), 200);
                    } else {
                        expect(resp, false, &[], "events").await?;
                    }
                }
                _ => {
                    expect(api.req(M::DELETE, &format!("/v1/jobs/{id}"), KEYS[who]).send().await.unwrap(), own, &[200, 202], "cancel").await?;
                    if own {
                        model.cancelled.insert(id);
                    }
                }
            }
        }
        Op::List { who } => {
            let mut seen = HashSet::new();
            for state in ["", "queued", "running", "succeeded", "cancelled"] {
                let path = format!("/v1/jobs?limit=100&state={state}");
                for id in ids_of(api.req(M::GET, &path, KEYS[who]).send().await.unwrap(), "jobs").await {
                    seen.insert(id);
                }
            }
            // The tenant's newest jobs are listed (each state's page holds 100), the other's never.
            let own: HashSet<String> = model.jobs.iter().rev().filter(|(_, o)| *o == who).take(10).map(|(j, _)| j.clone()).collect();
            let others: HashSet<String> = model.jobs.iter().filter(|(_, o)| *o != who).map(|(j, _)| j.clone()).collect();
            prop_assert!(seen.is_disjoint(&others), "a listing showed another tenant's job");
            prop_assert!(own.is_subset(&seen), "a listing missed the tenant's own jobs");
        }
        Op::ListSweepPoints { who, pick } if !model.sweeps.is_empty() => {
            let (sid, owner) = model.sweeps[pick % model.sweeps.len()].clone();
            let ids = ids_of(api.req(M::GET, &format!("/v1/jobs?sweep_id={sid}&limit=100"), KEYS[who]).send().await.unwrap(), "jobs").await;
            if owner == who {
                prop_assert_eq!(ids.len(), 2, "the sweep's two points");
            } else {
                prop_assert!(ids.is_empty(), "another tenant's sweep points were listed");
            }
        }
        Op::SubmitSweep { who } => {
            let resp = api.req(M::POST, "/v1/sweeps", KEYS[who]).json(&sweep_body()).send().await.unwrap();
            prop_assert_eq!(resp.status().as_u16(), 202);
            let v: Value = resp.json().await.unwrap();
            model.sweeps.push((v["id"].as_str().unwrap().to_string(), who));
        }
        Op::GetSweep { who, pick } | Op::CancelSweep { who, pick } if !model.sweeps.is_empty() => {
            let (sid, owner) = model.sweeps[pick % model.sweeps.len()].clone();
            let get = matches!(op, Op::GetSweep { .. });
            let method = if get { M::GET } else { M::DELETE };
            let body = expect(api.req(method, &format!("/v1/sweeps/{sid}"), KEYS[who]).send().await.unwrap(), owner == who, &[200, 202], "sweep").await?;
            if owner == who && get {
                model.check_not_cancelled_by_another(&sid, &body)?;
            } else if owner == who {
                model.cancelled.insert(sid.clone());
            }
            let plot = api.req(M::GET, &format!("/v1/sweeps/{sid}/plots/iterations.svg"), KEYS[who]).send().await.unwrap();
            if owner != who {
                prop_assert_eq!(plot.status().as_u16(), 404);
            }
        }
        Op::ListSweeps { who } => {
            let ids: HashSet<String> = ids_of(api.req(M::GET, "/v1/sweeps?limit=100", KEYS[who]).send().await.unwrap(), "sweeps").await.into_iter().collect();
            let want: HashSet<String> = model.sweeps.iter().filter(|(_, o)| *o == who).map(|(s, _)| s.clone()).collect();
            prop_assert_eq!(ids, want, "a tenant lists exactly its own sweeps");
        }
        _ => {}
    }
    Ok(())
}

/// No sequence of requests by tenant A reads, cancels or lists anything of tenant B (and the
/// other way round); an operator sees both; idempotency keys are per tenant.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_sequence_of_requests_crosses_tenants() {
    let keys = standard_keys();
    let server = service::spawn(Config {
        addr: "127.0.0.1:0".into(),
        workers: 1,
        queue_capacity: 10_000,
        client_queue_share: 1.0,
        api_keys_file: Some(keys.path.clone()),
        ..Config::default()
    })
    .await
    .expect("server starts");
    let api = Api { c: Client::builder().timeout(Duration::from_secs(20)).build().unwrap(), base: server.url() };
    let handle = tokio::runtime::Handle::current();
    let mut runner = TestRunner::new(crate::helpers::seeded::proptest_config(12));
    // One model for every case: the server keeps what earlier cases made.
    let model = std::sync::Mutex::new(Model::default());
    let result = runner.run(&prop::collection::vec(arb_op(), 5..30), |ops| {
        tokio::task::block_in_place(|| {
            handle.block_on(async {
                let mut m = std::mem::take(&mut *model.lock().unwrap());
                let mut out = Ok(());
                for op in &ops {
                    out = apply(&api, &mut m, op).await;
                    if out.is_err() {
                        break;
                    }
                }
                *model.lock().unwrap() = m;
                out
            })
        })
    });
    if let Err(e) = result {
        panic!("{e}");
    }
    // Every job, read by its owner at the end: none was cancelled by the other tenant.
    let model = model.into_inner().unwrap();
    for (id, owner) in &model.jobs {
        let rec: Value = api.req(reqwest::Method::GET, &format!("/v1/jobs/{id}"), KEYS[*owner]).send().await.unwrap().json().await.unwrap();
        if let Err(e) = model.check_not_cancelled_by_another(id, &rec) {
            panic!("{e}");
        }
    }
    // The operator lists every tenant's jobs.
    let jobs = model.jobs;
    let newest: HashSet<String> = jobs.iter().rev().take(20).map(|(j, _)| j.clone()).collect();
    let seen: HashSet<String> = ids_of(api.req(reqwest::Method::GET, "/v1/jobs?limit=100", KEY_OPS).send().await.unwrap(), "jobs")
        .await
        .into_iter()
        .collect();
    assert!(newest.is_subset(&seen), "the operator sees every tenant's newest jobs");
    let (id, owner) = jobs.last().unwrap().clone();
    let rec: Value = api.req(reqwest::Method::GET, &format!("/v1/jobs/{id}"), KEY_OPS).send().await.unwrap().json().await.unwrap();
    assert_eq!(rec["id"].as_str(), Some(id.as_str()), "owner {owner}");
    // A tenant's key is not an operator's: no /metrics under --metrics-require-key (here off:
    // open), and a wrong key is a 401.
    let wrong = api.req(reqwest::Method::GET, "/v1/jobs", "not-a-key-0123456789abcdef").send().await.unwrap();
    assert_eq!(wrong.status(), StatusCode::UNAUTHORIZED);
    let metrics = api.c.get(format!("{}/metrics", api.base)).send().await.unwrap().text().await.unwrap();
    for t in ["lab-a", "lab-b", "ops"] {
        assert!(metrics.contains(&format!("isac_uav_tenant_requests_total{{tenant=\"{t}\"}}")), "{t} on /metrics");
    }
    assert!(!metrics.contains(KEY_A) && !metrics.contains("argon2"), "no key material on /metrics");
    server.shutdown().await;
}

/// `--api-key` is the default tenant, which owns the rows stored before tenants; the keys
/// file's tenants do not see them. SIGHUP reloads the file: a removed key stops working, an
/// added one starts, and a file that no longer parses keeps the keys in force.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_is_the_default_tenant_and_sighup_reloads_the_keys() {
    let keys = standard_keys();
    let server = service::spawn(Config {
        addr: "127.0.0.1:0".into(),
        workers: 0,
        role: service::Role::Api,
        api_key: Some(KEY_LEGACY.into()),
        api_keys_file: Some(keys.path.clone()),
        metrics_require_key: true,
        ..Config::default()
    })
    .await
    .unwrap();
    let api = Api { c: Client::new(), base: server.url() };
    // A job of the one --api-key: the default tenant's, like every row stored before tenants
    // (the migration gives them `default`).
    let v: Value = api.req(reqwest::Method::POST, "/v1/jobs", KEY_LEGACY).json(&scenario()).send().await.unwrap().json().await.unwrap();
    let old_id = v["id"].as_str().unwrap().to_string();
    let get = |key: &'static str, path: String| {
        let r = api.req(reqwest::Method::GET, &path, key);
        async move { r.send().await.unwrap().status().as_u16() }
    };
    assert_eq!(get(KEY_LEGACY, format!("/v1/jobs/{old_id}")).await, 200, "the default tenant owns the old rows");
    assert_eq!(get(KEY_A, format!("/v1/jobs/{old_id}")).await, 404);
    assert_eq!(get(KEY_OPS, format!("/v1/jobs/{old_id}")).await, 200, "an operator sees every tenant");
    // /metrics under --metrics-require-key: an operator's key or the one --api-key, not a tenant's.
    assert_eq!(get(KEY_OPS, "/metrics".into()).await, 200);
    assert_eq!(get(KEY_LEGACY, "/metrics".into()).await, 200);
    assert_eq!(get(KEY_A, "/metrics".into()).await, 401);

    // SIGHUP with a file that does not parse: the keys in force stay.
    std::fs::write(&keys.path, "lab-a: not-a-hash\n").unwrap();
    let pid = std::process::id().to_string();
    let hup = || assert!(std::process::Command::new("kill").args(["-HUP", &pid]).status().unwrap().success());
    hup();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(get(KEY_A, "/v1/jobs".into()).await, 200, "a bad file keeps the keys in force");
    // SIGHUP with lab-a removed and lab-c added.
    const KEY_C: &str = "tenant-c-0123456789abcdef0123456789";
    let lines = [hash_key_line("lab-b", KEY_B, false).unwrap(), hash_key_line("lab-c", KEY_C, false).unwrap()];
    std::fs::write(&keys.path, lines.join("\n")).unwrap();
    hup();
    let until = std::time::Instant::now() + Duration::from_secs(10);
    while get(KEY_C, "/v1/jobs".into()).await != 200 {
        assert!(std::time::Instant::now() < until, "the added key never worked");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(get(KEY_A, "/v1/jobs".into()).await, 401, "a removed key stops working");
    assert_eq!(get(KEY_B, "/v1/jobs".into()).await, 200);
    assert_eq!(get(KEY_LEGACY, "/v1/jobs".into()).await, 200, "--api-key stays");
    server.shutdown().await;
}

/// A malformed keys file stops the server at start with the line's number, and `hash-key`
/// prints a line the server takes (the key read from stdin, never in the output).
#[test]
fn hash_key_and_a_malformed_keys_file() {
    use std::process::{Command, Stdio};
    let bin = env!("CARGO_BIN_EXE_isac-uav");
    let mut child = Command::new(bin).args(["hash-key", "lab-x", "--admin"]).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(b"a-key-of-thirty-two-characters-xx\n").unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let line = String::from_utf8(out.stdout).unwrap();
    assert!(line.starts_with("lab-x: $argon2id$") && line.trim_end().ends_with(" admin"), "{line}");
    assert!(!line.contains("a-key-of-thirty"), "{line}");
    let bad = keys_file(&[line.trim().to_string(), "# ok so far".into(), "lab-y $argon2id$nocolon".into()]);
    let out = Command::new(bin)
        .args(["serve", "--addr", "127.0.0.1:0", "--data-dir", ":memory:", "--api-keys-file"])
        .arg(&bad.path)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 3") && err.contains("name: hash"), "{err}");
}
