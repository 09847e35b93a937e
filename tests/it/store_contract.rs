//! The store contract: one suite of cases, run against every backend (SQLite in memory, SQLite
//! in a data dir, PostgreSQL in a throwaway cluster with a fresh database per case).
//!
//! Each case gets a fresh, empty store and is bounded in time; a backend's cases all run and the
//! failures are reported together. The cases name a run by (job, owner) as a worker would see
//! it; [`Runs`] keeps the claim each owner got, so a non-owner's write carries a claim the store
//! never handed out.

use std::collections::{BTreeMap, HashSet};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use isac_uav::service::jobs::{JobState, Progress};
use isac_uav::service::repo::postgres::PgDriver;
use isac_uav::service::repo::sqlite::SqliteDriver;
use isac_uav::service::repo::*;
use isac_uav::solver::Status;
use time::OffsetDateTime;
use tokio::sync::broadcast;
use uuid::Uuid;

use crate::helpers::TempDir;
use crate::helpers::pg::PgCluster;

const CASE_TIMEOUT: Duration = Duration::from_secs(60);
const NOTICE_WAIT: Duration = Duration::from_secs(5);
const HOUR: Duration = Duration::from_secs(3600);
const LEASE: Duration = Duration::from_secs(60);
const OPEN: Admission = Admission { queue_capacity: 100_000, per_client: 100_000 };

type Repo = Arc<Runs>;

/// Crashed starts after which the cases' claims fail a job: never, unless a case says so.
const NO_LIMIT: u32 = 1000;

/// A store and the claims its runs hold, by (job, owner).
struct Runs {
    store: Store,
    claims: std::sync::Mutex<std::collections::HashMap<(Uuid, String), ClaimRef>>,
}

impl std::ops::Deref for Runs {
    type Target = Store;
    fn deref(&self) -> &Store {
        &self.store
    }
}

/// How a case ends a run: the state it means, with a result, error and the last progress.
#[derive(Clone)]
struct Finish {
    state: JobState,
    result_json: Option<String>,
    error: Option<String>,
    progress: Option<Progress>,
    ttl: Duration,
}

impl Runs {
    fn new(store: Store) -> Repo {
        Arc::new(Runs { store, claims: Default::default() })
    }

    /// The claim `owner` holds on `id`, or one the store never handed out.
    fn run_of(&self, id: Uuid, owner: &str) -> ClaimRef {
        self.claims.lock().unwrap().get(&(id, owner.to_string())).copied().unwrap_or(ClaimRef {
            job: id,
            claim: Uuid::new_v4(),
            sweep: None,
        })
    }

    async fn claim(&self, owner: &str, lease: Duration) -> StoreResult<Option<Claimed>> {
        let c = self.store.claim(owner, lease, NO_LIMIT, HOUR).await?;
        if let Some(c) = &c {
            self.claims.lock().unwrap().insert((c.claim.job, owner.to_string()), c.claim);
        }
        Ok(c)
    }

    async fn heartbeat(&self, id: Uuid, owner: &str, lease: Duration) -> StoreResult<Owned> {
        self.store.heartbeat(self.run_of(id, owner), lease).await
    }

    async fn progress(&self, id: Uuid, owner: &str, progress: &[Progress]) -> StoreResult<Owned> {
        self.store.progress(self.run_of(id, owner), progress.to_vec()).await
    }

    async fn release(&self, id: Uuid, owner: &str, progress: Option<Progress>) -> StoreResult<Ended> {
        self.store.release(self.run_of(id, owner), progress.into_iter().collect(), HOUR).await
    }

    /// End a run the way a worker whose solver ended like `f.state` says would.
    async fn finish(&self, id: Uuid, owner: &str, f: Finish) -> StoreResult<Ended> {
        self.store.finish(self.run_of(id, owner), run_end(f)).await
    }

    /// [`Runs::finish`], and claim the next job for `owner` in the same transaction.
    async fn finish_and_claim(&self, id: Uuid, owner: &str, f: Finish) -> StoreResult<(Ended, Option<Claimed>)> {
        let next = NextClaim::new(owner, LEASE, NO_LIMIT, HOUR);
        let (ended, claimed) = self.store.finish_and_claim(self.run_of(id, owner), run_end(f), next).await?;
        if let Some(c) = &claimed {
            self.claims.lock().unwrap().insert((c.claim.job, owner.to_string()), c.claim);
        }
        Ok((ended, claimed))
    }
}

fn run_end(f: Finish) -> RunEnd {
    let outcome = match f.state {
        JobState::Failed => Err(f.error.clone().unwrap_or_else(|| "boom".into())),
        JobState::Cancelled => Ok((Status::Cancelled, f.result_json.clone())),
        _ => Ok((Status::Converged, f.result_json.clone())),
    };
    let stop = (f.state == JobState::Cancelled).then_some(StopReason::UserCancel);
    RunEnd { outcome, stop, progress: f.progress.into_iter().collect(), ttl: f.ttl }
}
type CaseFuture = Pin<Box<dyn Future<Output = ()> + Send>>;
type Case = fn(Repo) -> CaseFuture;

// ---------------------------------------------------------------------------------------------
// Helpers

fn new_job(priority: Priority) -> NewJob {
    let id = Uuid::new_v4();
    NewJob {
        id,
        scenario_json: format!("{{\"job\":\"{id}\"}}"),
        priority,
        request_id: Some(format!("req-{id}")),
        client: None,
        idempotency: None,
        sweep: None,
        deadline_in: None,
        tenant: isac_uav::service::repo::DEFAULT_TENANT.to_string(),
    }
}

/// An idempotency key of the anonymous client.
fn key(k: &str, fingerprint: &str) -> IdempotencyKey {
    IdempotencyKey { scope: idempotency_scope(None), key: k.into(), fingerprint: fingerprint.into() }
}

fn client_job(client: &str) -> NewJob {
    NewJob { client: Some(client.to_string()), ..new_job(Priority::Normal) }
}

async fn insert_new(repo: &Repo, job: NewJob) -> JobMeta {
    match repo.insert(job, OPEN).await.expect("insert") {
        Inserted::New(m) => m,
        other => panic!("expected New, got {other:?}"),
    }
}

async fn queued(repo: &Repo, n: usize, priority: Priority) -> Vec<Uuid> {
    let mut ids = Vec::new();
    for _ in 0..n {
        ids.push(insert_new(repo, new_job(priority)).await.id);
    }
    ids
}

fn progress(i: usize) -> Progress {
    Progress { iteration: i, objective_bps_hz: 1.0 + i as f64 / 10.0, elapsed_ms: i as f64 }
}

fn finish(state: JobState, ttl: Duration) -> Finish {
    Finish {
        state,
        result_json: Some(format!("{{\"state\":\"{}\"}}", state.as_str())),
        error: (state == JobState::Failed).then(|| "boom".to_string()),
        progress: Some(progress(7)),
        ttl,
    }
}

async fn claim(repo: &Repo, owner: &str) -> Claimed {
    repo.claim(owner, LEASE).await.expect("claim").expect("a queued job")
}

async fn meta(repo: &Repo, id: Uuid) -> JobMeta {
    repo.get_meta(id).await.expect("get_meta").expect("job exists")
}

async fn all_events(repo: &Repo, id: Uuid) -> Vec<StoredEvent> {
    repo.events_after(id, 0, 100_000).await.expect("events_after")
}

fn state_of(e: &StoredEvent) -> String {
    let v: serde_json::Value = serde_json::from_str(&e.data).expect("event data is JSON");
    v["state"].as_str().unwrap_or_default().to_string()
}

async fn wait_notice(rx: &mut broadcast::Receiver<Notice>, want: Notice) {
    let deadline = Instant::now() + NOTICE_WAIT;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, rx.recv()).await {
            Ok(Ok(n)) if n == want => return,
            Ok(Ok(_)) | Ok(Err(broadcast::error::RecvError::Lagged(_))) => continue,
            Ok(Err(e)) => panic!("notice channel closed waiting for {want:?}: {e}"),
            Err(_) => panic!("no {want:?} within {NOTICE_WAIT:?}"),
        }
    }
}

async fn sweep(repo: &Repo, points: u32, max_unfinished: u64) -> StoreResult<(SweepInserted, Vec<Uuid>)> {
    let id = Uuid::new_v4();
    let jobs: Vec<NewJob> = (0..points)
        .map(|i| NewJob { sweep: Some((id, i)), ..new_job(Priority::Background) })
        .collect();
    let ids = jobs.iter().map(|j| j.id).collect();
    let s = NewSweep {
        id,
        request_json: format!("{{\"sweep\":\"{id}\"}}"),
        parameter: "power".into(),
        client: Some("c".into()),
        tenant: isac_uav::service::repo::DEFAULT_TENANT.to_string(),
    };
    Ok((repo.insert_sweep(s, jobs, max_unfinished).await?, ids))
}

async fn new_sweep(repo: &Repo, points: u32) -> (SweepRow, Vec<Uuid>) {
    match sweep(repo, points, 1000).await.expect("insert_sweep") {
        (SweepInserted::New(row), ids) => (row, ids),
        (other, _) => panic!("expected a new sweep, got {other:?}"),
    }
}

/// Claim the queued job `id` (claiming and releasing others in the way is not needed: tests
/// only call this when `id` is next).
async fn claim_exact(repo: &Repo, owner: &str, id: Uuid) -> Claimed {
    let c = claim(repo, owner).await;
    assert_eq!(c.claim.job, id, "claim order");
    c
}

// ---------------------------------------------------------------------------------------------
// Cases

async fn round_trip(repo: Repo) {
    let job = NewJob {
        client: Some("alice".into()),
        deadline_in: Some(Duration::from_secs(30)),
        ..new_job(Priority::Interactive)
    };
    let (id, scenario, created) = (job.id, job.scenario_json.clone(), OffsetDateTime::now_utc());
    let m = insert_new(&repo, job.clone()).await;
    assert_eq!(m.id, id);
    assert_eq!(m.state, JobState::Queued);
    assert_eq!(m.attempts, 0);
    // The database's clock (the same machine's here).
    assert!(m.created_at >= created - Duration::from_secs(1) && m.created_at < created + Duration::from_secs(5), "{} vs {created}", m.created_at);
    assert!(m.started_at.is_none() && m.finished_at.is_none() && m.expires_at.is_none());
    assert!(!m.cancel_requested && m.lease_owner.is_none() && m.progress.is_none());
    assert_eq!(m.request_id.as_deref(), Some(format!("req-{id}").as_str()));
    let full = repo.get(id).await.unwrap().expect("stored");
    assert_eq!(full.meta, m);
    assert_eq!(full.scenario_json, scenario);
    assert_eq!(full.result_json, None);
    assert_eq!(meta(&repo, id).await, m);
    assert!(repo.get(Uuid::new_v4()).await.unwrap().is_none());
    assert!(repo.get_meta(Uuid::new_v4()).await.unwrap().is_none());
    let ev = all_events(&repo, id).await;
    assert_eq!(ev.len(), 1);
    assert_eq!((ev[0].id, ev[0].kind, state_of(&ev[0]).as_str()), (1, EventKind::State, "queued"));
    let c = claim(&repo, "r1").await;
    assert_eq!((c.claim.job, c.attempt, c.scenario_json.as_str()), (id, 1, scenario.as_str()));
    let left = c.deadline_left.expect("the deadline");
    assert!(left <= Duration::from_secs(30) && left > Duration::from_secs(20), "what is left of it: {left:?}");
    assert_eq!(c.request_id, m.request_id);
    assert!(!c.cancel_requested);
    let m = meta(&repo, id).await;
    assert_eq!((m.state, m.attempts, m.lease_owner.as_deref()), (JobState::Running, 1, Some("r1")));
    assert!(m.started_at.is_some());
    assert_eq!(repo.backend(), repo.backend().to_lowercase());
}

async fn capacity(repo: Repo) {
    let adm = Admission { queue_capacity: 3, per_client: 2 };
    for _ in 0..2 {
        assert!(matches!(repo.insert(client_job("a"), adm).await.unwrap(), Inserted::New(_)));
    }
    let third = client_job("a");
    let third_id = third.id;
    assert!(matches!(repo.insert(third, adm).await.unwrap(), Inserted::ClientShareFull { share: 2 }));
    assert!(repo.get_meta(third_id).await.unwrap().is_none(), "a refused job is not stored");
    assert!(matches!(repo.insert(client_job("b"), adm).await.unwrap(), Inserted::New(_)));
    assert!(matches!(repo.insert(client_job("b"), adm).await.unwrap(), Inserted::QueueFull));
    assert!(matches!(repo.insert(new_job(Priority::Normal), adm).await.unwrap(), Inserted::QueueFull));
    // Sweep points do not count against the queue.
    let point = NewJob { sweep: Some((Uuid::new_v4(), 0)), client: Some("a".into()), ..new_job(Priority::Background) };
    assert!(matches!(repo.insert(point, adm).await.unwrap(), Inserted::New(_)));
    // A running job no longer counts as queued.
    let c = claim(&repo, "r1").await;
    assert_ne!(c.attempt, 0);
    assert!(matches!(repo.insert(client_job("a"), adm).await.unwrap(), Inserted::New(_)));
    assert!(matches!(repo.insert(client_job("c"), adm).await.unwrap(), Inserted::QueueFull));
    let counts = repo.counts().await.unwrap();
    assert_eq!(counts[&JobState::Queued], 4, "3 jobs and a sweep point queued");
    // Racing inserts never overfill the queue (the check is in the insert's transaction).
    let adm = Admission { queue_capacity: 3 + 5, per_client: 100 };
    let tasks: Vec<_> = (0..20)
        .map(|i| {
            let repo = repo.clone();
            tokio::spawn(async move { repo.insert(client_job(&format!("racer{}", i % 3)), adm).await.unwrap() })
        })
        .collect();
    let mut new = 0;
    for t in tasks {
        match t.await.unwrap() {
            Inserted::New(_) => new += 1,
            Inserted::QueueFull => {}
            other => panic!("unexpected {other:?}"),
        }
    }
    assert_eq!(new, 5, "exactly the free places were taken");
    assert_eq!(repo.counts().await.unwrap()[&JobState::Queued], 4 + 5);
    let adm = Admission { queue_capacity: 1000, per_client: 4 };
    let tasks: Vec<_> = (0..12)
        .map(|_| {
            let repo = repo.clone();
            tokio::spawn(async move { repo.insert(client_job("greedy"), adm).await.unwrap() })
        })
        .collect();
    let mut new = 0;
    for t in tasks {
        match t.await.unwrap() {
            Inserted::New(_) => new += 1,
            Inserted::ClientShareFull { share: 4 } => {}
            other => panic!("unexpected {other:?}"),
        }
    }
    assert_eq!(new, 4, "one client's share holds under a race");
}

/// Inserts one after another fill a queue, and a client's share of it, to the last place:
/// once places are taken, an insert whose random place is taken looks for the first free one
/// from a random start and wraps round, so every free place is found, whichever is left.
async fn fills_to_the_last_place(repo: Repo) {
    let adm = Admission { queue_capacity: 48, per_client: 100 };
    for i in 0..48 {
        let r = repo.insert(new_job(Priority::Normal), adm).await.unwrap();
        assert!(matches!(r, Inserted::New(_)), "insert {i} of 48: {r:?}");
    }
    assert!(matches!(repo.insert(new_job(Priority::Normal), adm).await.unwrap(), Inserted::QueueFull));
    // Places freed anywhere (claimed jobs no longer hold one) are found again.
    for _ in 0..7 {
        claim(&repo, "r1").await;
    }
    for i in 0..7 {
        let r = repo.insert(new_job(Priority::Normal), adm).await.unwrap();
        assert!(matches!(r, Inserted::New(_)), "refill {i} of 7: {r:?}");
    }
    assert!(matches!(repo.insert(new_job(Priority::Normal), adm).await.unwrap(), Inserted::QueueFull));
    // A client's share, in a queue with room.
    let adm = Admission { queue_capacity: 1000, per_client: 24 };
    for i in 0..24 {
        let r = repo.insert(client_job("filler"), adm).await.unwrap();
        assert!(matches!(r, Inserted::New(_)), "client insert {i} of 24: {r:?}");
    }
    assert!(matches!(repo.insert(client_job("filler"), adm).await.unwrap(), Inserted::ClientShareFull { share: 24 }));
    assert_eq!(repo.counts().await.unwrap()[&JobState::Queued], 48 + 24);
}

async fn idempotency(repo: Repo) {
    let first = NewJob { idempotency: Some(key("key-1", "fp-1")), ..new_job(Priority::Normal) };
    let first_id = insert_new(&repo, first).await.id;
    let again = NewJob { idempotency: Some(key("key-1", "fp-1")), ..new_job(Priority::Normal) };
    let again_id = again.id;
    match repo.insert(again, OPEN).await.unwrap() {
        Inserted::Existing { job, same_request } => {
            assert_eq!(job.id, first_id);
            assert!(same_request);
        }
        other => panic!("expected Existing, got {other:?}"),
    }
    let other = NewJob { idempotency: Some(key("key-1", "fp-2")), ..new_job(Priority::Normal) };
    match repo.insert(other, OPEN).await.unwrap() {
        Inserted::Existing { job, same_request } => {
            assert_eq!(job.id, first_id);
            assert!(!same_request);
        }
        other => panic!("expected Existing, got {other:?}"),
    }
    assert!(repo.get_meta(again_id).await.unwrap().is_none(), "no second row");
    // Keys belong to their client (issue 16: they were global): another API key's `key-1`, with
    // another body, is another job.
    let theirs = IdempotencyKey { scope: idempotency_scope(Some("their-api-key")), ..key("key-1", "fp-2") };
    let theirs_id = insert_new(&repo, NewJob { idempotency: Some(theirs.clone()), ..new_job(Priority::Normal) }).await.id;
    assert_ne!(theirs_id, first_id);
    match repo.insert(NewJob { idempotency: Some(theirs), ..new_job(Priority::Normal) }, OPEN).await.unwrap() {
        Inserted::Existing { job, same_request: true } => assert_eq!(job.id, theirs_id),
        other => panic!("expected their job, got {other:?}"),
    }
    assert_ne!(idempotency_scope(Some("a")), idempotency_scope(Some("b")));
    assert_ne!(idempotency_scope(Some("a")), idempotency_scope(None));
    assert!(!idempotency_scope(Some("secret-key")).contains("secret"), "the scope does not hold the key");
    // An existing key wins even over a full queue.
    let full = Admission { queue_capacity: 0, per_client: 0 };
    let dup = NewJob { idempotency: Some(key("key-1", "fp-1")), ..new_job(Priority::Normal) };
    assert!(matches!(repo.insert(dup, full).await.unwrap(), Inserted::Existing { same_request: true, .. }));
    // Racing inserts of one key: exactly one row.
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let repo = repo.clone();
        tasks.push(tokio::spawn(async move {
            let j = NewJob { idempotency: Some(key("key-race", "fp")), ..new_job(Priority::Normal) };
            repo.insert(j, OPEN).await.unwrap()
        }));
    }
    let mut new = 0;
    let mut ids = HashSet::new();
    for t in tasks {
        match t.await.unwrap() {
            Inserted::New(m) => {
                new += 1;
                ids.insert(m.id);
            }
            Inserted::Existing { job, same_request } => {
                assert!(same_request);
                ids.insert(job.id);
            }
            other => panic!("unexpected {other:?}"),
        }
    }
    assert_eq!((new, ids.len()), (1, 1), "one insert wins, the others see its job");
    assert_eq!(repo.counts().await.unwrap()[&JobState::Queued], 3);
}

async fn claim_order(repo: Repo) {
    assert!(repo.claim("r1", LEASE).await.unwrap().is_none(), "claim on empty");
    let a = queued(&repo, 1, Priority::Normal).await[0];
    let bg = queued(&repo, 1, Priority::Background).await[0];
    let b = queued(&repo, 1, Priority::Interactive).await[0];
    let c = queued(&repo, 1, Priority::Normal).await[0];
    let d = queued(&repo, 1, Priority::Interactive).await[0];
    let mut order = Vec::new();
    while let Some(c) = repo.claim("r1", LEASE).await.unwrap() {
        assert_eq!(c.attempt, 1);
        order.push(c.claim.job);
    }
    assert_eq!(order, vec![b, d, a, c, bg]);
    assert!(repo.claim("r1", LEASE).await.unwrap().is_none());
}

async fn lease_ownership(repo: Repo) {
    let id = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", id).await;
    assert_eq!(repo.heartbeat(id, "r1", LEASE).await.unwrap(), Owned::Yes { cancel_requested: false });
    assert_eq!(repo.heartbeat(id, "r2", LEASE).await.unwrap(), Owned::Lost);
    assert_eq!(repo.progress(id, "r2", &[progress(1)]).await.unwrap(), Owned::Lost);
    assert_eq!(repo.release(id, "r2", None).await.unwrap(), Ended::Lost);
    let before_events = all_events(&repo, id).await;
    let before = meta(&repo, id).await;
    assert_eq!(repo.finish(id, "r2", finish(JobState::Succeeded, HOUR)).await.unwrap(), Ended::Lost);
    assert_eq!(meta(&repo, id).await, before, "a non-owner's finish changes nothing");
    assert_eq!(all_events(&repo, id).await, before_events);
    assert!(repo.get(id).await.unwrap().unwrap().result_json.is_none());
    assert_eq!(repo.heartbeat(Uuid::new_v4(), "r1", LEASE).await.unwrap(), Owned::Lost, "unknown job");
    assert_eq!(repo.progress(id, "r1", &[]).await.unwrap(), Owned::Yes { cancel_requested: false });
}

async fn reap_and_attempts(repo: Repo) {
    let id = queued(&repo, 1, Priority::Normal).await[0];
    let keep = queued(&repo, 1, Priority::Background).await[0];
    for attempt in 1..=3u32 {
        let c = repo.claim("r1", Duration::from_millis(1)).await.unwrap().expect("claim");
        assert_eq!((c.claim.job, c.attempt), (id, attempt));
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert_eq!(repo.heartbeat(id, "r2", LEASE).await.unwrap(), Owned::Lost);
        let reaped = repo.reap(3, HOUR, false).await.unwrap();
        if attempt < 3 {
            assert_eq!(reaped, Reaped { requeued: vec![id], failed: vec![] });
            let m = meta(&repo, id).await;
            assert_eq!((m.state, m.attempts, m.lease_owner.clone()), (JobState::Queued, attempt, None));
            // The old owner lost it.
            assert_eq!(repo.heartbeat(id, "r1", LEASE).await.unwrap(), Owned::Lost);
        } else {
            assert_eq!(reaped, Reaped { requeued: vec![], failed: vec![id] });
        }
    }
    let m = meta(&repo, id).await;
    assert_eq!((m.state, m.attempts), (JobState::Failed, 3));
    assert!(m.error.as_deref().unwrap_or_default().contains("3 starts"), "reason: {:?}", m.error);
    assert!(m.finished_at.is_some() && m.expires_at.is_some() && m.lease_owner.is_none());
    let ev = all_events(&repo, id).await;
    let tail: Vec<_> = ev.iter().rev().take(2).map(|e| (e.kind, state_of(e))).collect();
    assert_eq!(tail, vec![(EventKind::Done, "failed".into()), (EventKind::State, "failed".into())]);
    // A live lease is not reaped; `all_running` reaps it anyway.
    let c = claim_exact(&repo, "r1", keep).await;
    assert_eq!(repo.reap(3, HOUR, false).await.unwrap(), Reaped::default());
    assert_eq!(repo.reap(3, HOUR, true).await.unwrap(), Reaped { requeued: vec![c.claim.job], failed: vec![] });
    assert_eq!(claim(&repo, "r2").await.attempt, 2);
}

/// Issue 16: a claim never checked `--max-attempts`. A job that already crashed as often as the
/// claimant allows is failed, with the reason, and the claim takes the next job.
async fn claim_refuses_past_max_attempts(repo: Repo) {
    let id = queued(&repo, 1, Priority::Normal).await[0];
    for crash in 1..=2u32 {
        let c = repo.store.claim("r1", Duration::from_millis(1), 10, HOUR).await.unwrap().expect("claim");
        assert_eq!((c.claim.job, c.attempt), (id, crash));
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert_eq!(repo.reap(10, HOUR, false).await.unwrap().requeued, vec![id], "crash {crash}");
    }
    let next = queued(&repo, 1, Priority::Normal).await[0];
    let c = repo.store.claim("r2", LEASE, 2, HOUR).await.unwrap().expect("the next job");
    assert_eq!((c.claim.job, c.attempt), (next, 1), "the job past the limit is not started");
    let m = meta(&repo, id).await;
    assert_eq!((m.state, m.attempts), (JobState::Failed, 2));
    let why = m.error.unwrap_or_default();
    assert!(why.contains("2 starts") && why.contains("crash") && why.contains("--max-attempts is 2"), "{why}");
    assert!(m.finished_at.is_some() && m.expires_at.is_some() && m.lease_owner.is_none());
    let ev = all_events(&repo, id).await;
    assert_eq!((ev.last().unwrap().kind, state_of(ev.last().unwrap()).as_str()), (EventKind::Done, "failed"));
    assert!(repo.store.claim("r2", LEASE, 2, HOUR).await.unwrap().is_none());
}

async fn finish_writes_everything(repo: Repo) {
    let id = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", id).await;
    let ps: Vec<Progress> = (1..=3).map(progress).collect();
    assert_eq!(repo.progress(id, "r1", &ps).await.unwrap(), Owned::Yes { cancel_requested: false });
    assert_eq!(meta(&repo, id).await.progress, Some(progress(3)));
    let before = OffsetDateTime::now_utc();
    assert_eq!(repo.finish(id, "r1", finish(JobState::Succeeded, HOUR)).await.unwrap(), Ended::Final(JobState::Succeeded));
    let full = repo.get(id).await.unwrap().unwrap();
    let m = &full.meta;
    assert_eq!(m.state, JobState::Succeeded);
    assert_eq!(full.result_json.as_deref(), Some("{\"state\":\"succeeded\"}"));
    assert_eq!(m.progress, Some(progress(7)));
    assert!(m.lease_owner.is_none());
    let finished = m.finished_at.expect("finished_at");
    assert!(finished >= before - Duration::from_secs(1));
    assert_eq!(m.expires_at, Some(finished + HOUR));
    let ev = all_events(&repo, id).await;
    // The progress still pending at the end (7) goes with the outcome.
    assert_eq!(ev.iter().map(|e| e.id).collect::<Vec<_>>(), (1..=8).collect::<Vec<u64>>(), "numbered 1..n");
    let kinds: Vec<EventKind> = ev.iter().map(|e| e.kind).collect();
    use EventKind as K;
    assert_eq!(kinds, vec![K::State, K::State, K::Progress, K::Progress, K::Progress, K::Progress, K::State, K::Done]);
    assert_eq!(state_of(&ev[1]), "running");
    assert_eq!(serde_json::from_str::<Progress>(&ev[5].data).unwrap(), progress(7));
    assert_eq!(state_of(&ev[6]), "succeeded");
    assert_eq!(state_of(&ev[7]), "succeeded");
    let p: Progress = serde_json::from_str(&ev[3].data).unwrap();
    assert_eq!(p, progress(2));
    // Finished: every owner write is refused.
    assert_eq!(repo.heartbeat(id, "r1", LEASE).await.unwrap(), Owned::Lost);
    assert_eq!(repo.finish(id, "r1", finish(JobState::Failed, HOUR)).await.unwrap(), Ended::Lost);
    assert_eq!(meta(&repo, id).await.state, JobState::Succeeded);
    // A failed finish keeps its error.
    let f = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", f).await;
    repo.finish(f, "r1", Finish { result_json: None, ..finish(JobState::Failed, HOUR) }).await.unwrap();
    let full = repo.get(f).await.unwrap().unwrap();
    assert_eq!((full.meta.state, full.meta.error.as_deref(), full.result_json), (JobState::Failed, Some("boom"), None));
}

/// A finish with the next claim in one transaction does what the two would do one after the
/// other: the outcome written whole, the next job (priority first) claimed and counted; a run
/// whose claim is gone writes nothing and still claims; a cancel requested meanwhile ends the
/// run `cancelled`; with the queue empty, nothing is claimed.
async fn finish_then_claim(repo: Repo) {
    let first = queued(&repo, 1, Priority::Normal).await[0];
    let low = queued(&repo, 1, Priority::Background).await[0];
    let high = queued(&repo, 1, Priority::Interactive).await[0];
    claim_exact(&repo, "r1", high).await;
    let (ended, next) = repo.finish_and_claim(high, "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
    assert_eq!(ended, Ended::Final(JobState::Succeeded));
    let next = next.expect("the next job claimed with the outcome");
    assert_eq!((next.claim.job, next.attempt), (first, 1), "normal before background, the start counted");
    let done = repo.get(high).await.unwrap().unwrap();
    assert_eq!(done.result_json.as_deref(), Some("{\"state\":\"succeeded\"}"));
    assert_eq!((done.meta.progress, done.meta.lease_owner.clone()), (Some(progress(7)), None));
    let ev = all_events(&repo, high).await;
    assert_eq!((ev.last().unwrap().kind, state_of(ev.last().unwrap()).as_str()), (EventKind::Done, "succeeded"));
    let m = meta(&repo, first).await;
    assert_eq!((m.state, m.attempts, m.lease_owner.as_deref()), (JobState::Running, 1, Some("r1")));
    assert_eq!(state_of(all_events(&repo, first).await.last().unwrap()), "running");
    assert_eq!(repo.heartbeat(first, "r1", LEASE).await.unwrap(), Owned::Yes { cancel_requested: false });

    // A cancel requested during the run: the run ends cancelled (its result kept), and the next
    // job is still claimed.
    assert!(matches!(repo.request_cancel(first, HOUR).await.unwrap(), Some(CancelOutcome::Requested(_))));
    let (ended, next) = repo.finish_and_claim(first, "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
    assert_eq!(ended, Ended::Final(JobState::Cancelled), "a DELETE answered 202 never ends succeeded");
    assert_eq!(repo.get(first).await.unwrap().unwrap().result_json.as_deref(), Some("{\"state\":\"succeeded\"}"));
    assert_eq!(next.expect("the background job").claim.job, low);

    // The run's claim is gone (reaped and taken by r2): it writes nothing, and claims on.
    let (stale, other) = (low, queued(&repo, 1, Priority::Background).await[0]);
    assert_eq!(repo.reap(NO_LIMIT, HOUR, true).await.unwrap().requeued, vec![stale]);
    claim_exact(&repo, "r2", stale).await;
    let (ended, next) = repo.finish_and_claim(stale, "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
    assert_eq!(ended, Ended::Lost);
    assert_eq!(next.expect("the other job").claim.job, other);
    let m = meta(&repo, stale).await;
    assert_eq!((m.state, m.lease_owner.as_deref(), m.attempts), (JobState::Running, Some("r2"), 2));
    assert!(repo.get(stale).await.unwrap().unwrap().result_json.is_none(), "no result from the stale run");

    // The queue is empty: the outcome is written and nothing claimed.
    let (ended, next) = repo.finish_and_claim(other, "r1", finish(JobState::Failed, HOUR)).await.unwrap();
    assert_eq!(ended, Ended::Final(JobState::Failed));
    assert!(next.is_none());
    assert_eq!(meta(&repo, other).await.error.as_deref(), Some("boom"));
}

async fn release_requeues(repo: Repo) {
    let id = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", id).await;
    assert_eq!(repo.release(id, "r1", Some(progress(4))).await.unwrap(), Ended::Released);
    let m = meta(&repo, id).await;
    // A graceful hand-back is not a crash: its start does not count.
    assert_eq!((m.state, m.attempts, m.lease_owner.clone(), m.progress), (JobState::Queued, 0, None, Some(progress(4))));
    assert_eq!(repo.heartbeat(id, "r1", LEASE).await.unwrap(), Owned::Lost);
    let ev = all_events(&repo, id).await;
    assert_eq!(state_of(ev.last().unwrap()), "queued");
    assert_eq!(claim(&repo, "r2").await.attempt, 1);
}

async fn cancels(repo: Repo) {
    assert!(repo.request_cancel(Uuid::new_v4(), HOUR).await.unwrap().is_none());
    let q = queued(&repo, 1, Priority::Normal).await[0];
    match repo.request_cancel(q, HOUR).await.unwrap() {
        Some(CancelOutcome::Cancelled(m)) => {
            assert_eq!(m.state, JobState::Cancelled);
            assert!(m.cancel_requested);
            assert_eq!(m.expires_at, m.finished_at.map(|f| f + HOUR));
        }
        other => panic!("expected Cancelled, got {other:?}"),
    }
    let ev = all_events(&repo, q).await;
    assert_eq!((ev.last().unwrap().kind, state_of(ev.last().unwrap()).as_str()), (EventKind::Done, "cancelled"));
    assert!(repo.claim("r1", LEASE).await.unwrap().is_none(), "a cancelled job is not claimed");

    let r = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", r).await;
    match repo.request_cancel(r, HOUR).await.unwrap() {
        Some(CancelOutcome::Requested(m)) => assert_eq!((m.state, m.cancel_requested), (JobState::Running, true)),
        other => panic!("expected Requested, got {other:?}"),
    }
    assert_eq!(repo.heartbeat(r, "r1", LEASE).await.unwrap(), Owned::Yes { cancel_requested: true });
    assert_eq!(repo.progress(r, "r1", &[progress(1)]).await.unwrap(), Owned::Yes { cancel_requested: true });
    repo.finish(r, "r1", finish(JobState::Cancelled, HOUR)).await.unwrap();
    let done = meta(&repo, r).await;
    match repo.request_cancel(r, HOUR).await.unwrap() {
        Some(CancelOutcome::Finished(m)) => assert_eq!(m, done),
        other => panic!("expected Finished, got {other:?}"),
    }
    assert_eq!(meta(&repo, r).await, done, "cancel of a finished job changes nothing");

    // A cancel requested before a reap shows in the next claim.
    let x = queued(&repo, 1, Priority::Normal).await[0];
    repo.claim("r1", Duration::from_millis(1)).await.unwrap().unwrap();
    assert!(matches!(repo.request_cancel(x, HOUR).await.unwrap(), Some(CancelOutcome::Requested(_))));
    tokio::time::sleep(Duration::from_millis(20)).await;
    assert_eq!(repo.reap(5, HOUR, false).await.unwrap().requeued, vec![x]);
    assert!(claim(&repo, "r2").await.cancel_requested);
}

async fn events_paging_and_trim(repo: Repo) {
    let id = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", id).await;
    let total = EVENT_LOG_CAPACITY as usize + 300;
    let mut i = 0;
    while i < total {
        let batch: Vec<Progress> = (i..(i + 97).min(total)).map(progress).collect();
        i += batch.len();
        assert!(matches!(repo.progress(id, "r1", &batch).await.unwrap(), Owned::Yes { .. }));
    }
    repo.finish(id, "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
    let all = all_events(&repo, id).await;
    // queued, running, the progress, the final progress (7) with the outcome, succeeded, done.
    let last_id = 2 + total as u64 + 1 + 2;
    assert_eq!(all.last().unwrap().id, last_id, "ids keep counting through trims");
    assert!(all.windows(2).all(|w| w[0].id < w[1].id), "oldest first");
    let n_progress = all.iter().filter(|e| e.kind == EventKind::Progress).count();
    assert!(n_progress <= EVENT_LOG_CAPACITY as usize, "progress trimmed: {n_progress}");
    assert!(n_progress >= EVENT_LOG_CAPACITY as usize - 100, "recent progress kept: {n_progress}");
    let states: Vec<(u64, String)> =
        all.iter().filter(|e| e.kind == EventKind::State).map(|e| (e.id, state_of(e))).collect();
    assert_eq!(states, vec![(1, "queued".into()), (2, "running".into()), (last_id - 1, "succeeded".into())]);
    // The kept progress events are the newest, contiguous up to the terminal state.
    let prog: Vec<u64> = all.iter().filter(|e| e.kind == EventKind::Progress).map(|e| e.id).collect();
    assert!(prog.windows(2).all(|w| w[1] == w[0] + 1));
    assert_eq!(*prog.last().unwrap(), last_id - 2);
    assert_eq!(serde_json::from_str::<Progress>(&all[all.len() - 3].data).unwrap(), progress(7));
    // Paging reads the same events.
    let mut paged = Vec::new();
    let mut after = 0;
    loop {
        let page = repo.events_after(id, after, 100).await.unwrap();
        assert!(page.len() <= 100);
        let Some(last) = page.last() else { break };
        after = last.id;
        paged.extend(page);
    }
    assert_eq!(paged, all);
    assert!(repo.events_after(id, last_id, 10).await.unwrap().is_empty());
    assert_eq!(repo.events_after(id, last_id - 2, 10).await.unwrap().len(), 2);
    assert!(repo.events_after(Uuid::new_v4(), 0, 10).await.unwrap().is_empty());
}

async fn listing(repo: Repo) {
    let ids = queued(&repo, 7, Priority::Normal).await;
    let newest: Vec<Uuid> = ids.iter().rev().copied().collect();
    let p1 = repo.list(&JobFilter::default(), 3, None).await.unwrap();
    assert_eq!(p1.items.iter().map(|m| m.id).collect::<Vec<_>>(), newest[..3]);
    let c1 = p1.next_cursor.expect("more");
    let p2 = repo.list(&JobFilter::default(), 3, Some(&c1)).await.unwrap();
    assert_eq!(p2.items.iter().map(|m| m.id).collect::<Vec<_>>(), newest[3..6]);
    let p3 = repo.list(&JobFilter::default(), 3, p2.next_cursor.as_deref()).await.unwrap();
    assert_eq!(p3.items.iter().map(|m| m.id).collect::<Vec<_>>(), newest[6..]);
    assert!(p3.next_cursor.is_none());
    assert!(p1.items.iter().chain(&p2.items).chain(&p3.items).collect::<Vec<_>>().windows(2).all(|w| w[0].created_at >= w[1].created_at), "newest first by created_at too");
    // An exact multiple: no cursor to an empty page.
    let p = repo.list(&JobFilter::default(), 7, None).await.unwrap();
    assert_eq!((p.items.len(), p.next_cursor), (7, None));
    // Filters.
    for &id in &ids[..2] {
        repo.request_cancel(id, HOUR).await.unwrap();
    }
    let f = JobFilter { state: Some(JobState::Cancelled), sweep: None, tenant: None };
    let p = repo.list(&f, 1, None).await.unwrap();
    assert_eq!(p.items.iter().map(|m| m.id).collect::<Vec<_>>(), vec![ids[1]]);
    let p = repo.list(&f, 1, p.next_cursor.as_deref()).await.unwrap();
    assert_eq!(p.items.iter().map(|m| m.id).collect::<Vec<_>>(), vec![ids[0]]);
    assert!(p.next_cursor.is_none());
    let (s, points) = new_sweep(&repo, 3).await;
    let f = JobFilter { state: None, sweep: Some(s.id), tenant: None };
    let p = repo.list(&f, 10, None).await.unwrap();
    assert_eq!(p.items.iter().map(|m| m.id).collect::<Vec<_>>(), points.iter().rev().copied().collect::<Vec<_>>());
    assert!(p.items.iter().all(|m| m.sweep.map(|(sid, _)| sid) == Some(s.id)));
    let f = JobFilter { state: Some(JobState::Running), sweep: None, tenant: None };
    assert!(repo.list(&f, 10, None).await.unwrap().items.is_empty());
    let p = repo.list(&JobFilter::default(), 100, None).await.unwrap();
    assert_eq!(p.items.len(), 10);
    for bad in ["abc", "0", "-3", "", "1.5"] {
        match repo.list(&JobFilter::default(), 3, Some(bad)).await {
            Err(StoreError::BadCursor(c)) => assert_eq!(c, bad),
            other => panic!("cursor {bad:?}: expected BadCursor, got {other:?}"),
        }
        assert!(matches!(repo.list_sweeps(&SweepFilter::default(), 3, Some(bad)).await, Err(StoreError::BadCursor(_))));
    }
}

async fn counting(repo: Repo) {
    let counts = repo.counts().await.unwrap();
    assert_eq!(counts.len(), JobState::ALL.len(), "every state present");
    assert!(counts.values().all(|&n| n == 0));
    let ids = queued(&repo, 5, Priority::Normal).await;
    claim_exact(&repo, "r1", ids[0]).await;
    claim_exact(&repo, "r1", ids[1]).await;
    repo.finish(ids[1], "r1", finish(JobState::Failed, HOUR)).await.unwrap();
    repo.request_cancel(ids[4], HOUR).await.unwrap();
    let want: BTreeMap<JobState, u64> = [
        (JobState::Queued, 2),
        (JobState::Running, 1),
        (JobState::Succeeded, 0),
        (JobState::Failed, 1),
        (JobState::Cancelled, 1),
    ]
    .into_iter()
    .collect();
    assert_eq!(repo.counts().await.unwrap(), want);
}

async fn sweeps(repo: Repo) {
    let (row, points) = new_sweep(&repo, 3).await;
    assert_eq!((row.total(), row.count(JobState::Queued), row.state()), (3, 3, JobState::Queued));
    assert_eq!(row.parameter, "power");
    assert!(row.finished_at.is_none() && !row.cancel_requested);
    assert!(matches!(sweep(&repo, 2, 1).await.unwrap().0, SweepInserted::TooMany));
    assert_eq!(repo.get_sweep(row.id).await.unwrap().as_ref(), Some(&row));
    assert!(repo.get_sweep(Uuid::new_v4()).await.unwrap().is_none());
    let pts = repo.sweep_points(row.id, false).await.unwrap();
    assert_eq!(pts.iter().map(|p| (p.index, p.job_id)).collect::<Vec<_>>(), vec![(0, points[0]), (1, points[1]), (2, points[2])]);
    assert!(pts.iter().all(|p| p.state == JobState::Queued && p.result_json.is_none()));
    // Points are background jobs: a submitted job goes first.
    let normal = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", normal).await;
    for (i, &p) in points.iter().enumerate() {
        claim_exact(&repo, "r1", p).await;
        assert_eq!(repo.get_sweep(row.id).await.unwrap().unwrap().state(), JobState::Running);
        repo.finish(p, "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
        let s = repo.get_sweep(row.id).await.unwrap().unwrap();
        assert_eq!(s.done(), i as u64 + 1);
    }
    let s = repo.get_sweep(row.id).await.unwrap().unwrap();
    assert_eq!(s.state(), JobState::Succeeded);
    let last = meta(&repo, points[2]).await.finished_at;
    assert_eq!(s.finished_at, last);
    assert_eq!(s.expires_at, meta(&repo, points[0]).await.expires_at, "earliest expiry");
    let with = repo.sweep_points(row.id, true).await.unwrap();
    assert!(with.iter().all(|p| p.state == JobState::Succeeded && p.result_json.as_deref() == Some("{\"state\":\"succeeded\"}")));
    assert!(repo.sweep_points(row.id, false).await.unwrap().iter().all(|p| p.result_json.is_none()));
    assert!(repo.sweep_points(Uuid::new_v4(), true).await.unwrap().is_empty());
    // The first sweep finished: room for another.
    let (failing, fpoints) = match sweep(&repo, 2, 1).await.unwrap() {
        (SweepInserted::New(r), ids) => (r, ids),
        other => panic!("expected New, got {other:?}"),
    };
    for &p in &fpoints {
        claim_exact(&repo, "r1", p).await;
    }
    repo.finish(fpoints[0], "r1", finish(JobState::Failed, HOUR)).await.unwrap();
    assert_eq!(repo.get_sweep(failing.id).await.unwrap().unwrap().state(), JobState::Running);
    repo.finish(fpoints[1], "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
    let fs = repo.get_sweep(failing.id).await.unwrap().unwrap();
    assert_eq!(fs.state(), JobState::Failed);
    // Cancelling a finished sweep changes nothing.
    assert_eq!(repo.cancel_sweep(row.id, HOUR).await.unwrap().as_ref(), Some(&s));
    assert_eq!(repo.get_sweep(row.id).await.unwrap().unwrap().state(), JobState::Succeeded);
    assert_eq!(repo.cancel_sweep(failing.id, HOUR).await.unwrap().as_ref(), Some(&fs));
    assert_eq!(repo.sweep_points(failing.id, true).await.unwrap()[0].error.as_deref(), Some("boom"));
    // Cancel: queued points at once, running ones flagged.
    let (cs, cpoints) = new_sweep(&repo, 3).await;
    claim_exact(&repo, "r1", cpoints[0]).await;
    assert!(repo.cancel_sweep(Uuid::new_v4(), HOUR).await.unwrap().is_none());
    let after = repo.cancel_sweep(cs.id, HOUR).await.unwrap().expect("sweep exists");
    assert!(after.cancel_requested);
    assert_eq!((after.count(JobState::Running), after.count(JobState::Cancelled)), (1, 2));
    assert_eq!(after.state(), JobState::Running);
    assert_eq!(repo.heartbeat(cpoints[0], "r1", LEASE).await.unwrap(), Owned::Yes { cancel_requested: true });
    assert!(repo.claim("r1", LEASE).await.unwrap().is_none(), "cancelled points are not claimed");
    repo.finish(cpoints[0], "r1", finish(JobState::Cancelled, HOUR)).await.unwrap();
    assert_eq!(repo.get_sweep(cs.id).await.unwrap().unwrap().state(), JobState::Cancelled);
    // Listing: newest first, paging, state filter.
    let all = repo.list_sweeps(&SweepFilter::default(), 10, None).await.unwrap();
    assert_eq!(all.items.iter().map(|s| s.id).collect::<Vec<_>>(), vec![cs.id, failing.id, row.id]);
    assert!(all.next_cursor.is_none());
    let p1 = repo.list_sweeps(&SweepFilter::default(), 2, None).await.unwrap();
    assert_eq!(p1.items.iter().map(|s| s.id).collect::<Vec<_>>(), vec![cs.id, failing.id]);
    let p2 = repo.list_sweeps(&SweepFilter::default(), 2, Some(&p1.next_cursor.expect("more"))).await.unwrap();
    assert_eq!((p2.items.iter().map(|s| s.id).collect::<Vec<_>>(), p2.next_cursor), (vec![row.id], None));
    let p = repo.list_sweeps(&SweepFilter::default(), 3, None).await.unwrap();
    assert!(p.next_cursor.is_none(), "an exact multiple has no cursor");
    for (state, want) in [
        (JobState::Succeeded, vec![row.id]),
        (JobState::Failed, vec![failing.id]),
        (JobState::Cancelled, vec![cs.id]),
        (JobState::Queued, vec![]),
    ] {
        let p = repo.list_sweeps(&SweepFilter { state: Some(state), tenant: None }, 10, None).await.unwrap();
        assert_eq!(p.items.iter().map(|s| s.id).collect::<Vec<_>>(), want, "{state:?}");
    }
    let (q, _) = new_sweep(&repo, 1).await;
    let p = repo.list_sweeps(&SweepFilter { state: Some(JobState::Queued), tenant: None }, 1, None).await.unwrap();
    assert_eq!((p.items.iter().map(|s| s.id).collect::<Vec<_>>(), p.next_cursor), (vec![q.id], None));
}

async fn retention_rules(repo: Repo) {
    // Expiry is judged by the store's clock, stepped past a zero TTL rather than slept past
    // (a step far below the hour-long TTLs, which must not expire).
    const STEP: Duration = Duration::from_secs(1);
    // TTL: an expired finished job goes, with its events and result.
    let gone = queued(&repo, 1, Priority::Normal).await[0];
    claim_exact(&repo, "r1", gone).await;
    repo.finish(gone, "r1", finish(JobState::Succeeded, Duration::ZERO)).await.unwrap();
    let unfinished = queued(&repo, 2, Priority::Normal).await;
    claim_exact(&repo, "r1", unfinished[0]).await;
    repo.advance_retention_clock(STEP);
    assert_eq!(repo.retention(Retention { ttl: HOUR, max_jobs: 1000 }).await.unwrap(), 1);
    assert!(repo.get(gone).await.unwrap().is_none());
    assert!(all_events(&repo, gone).await.is_empty());
    // max_jobs: the oldest finished go first; unfinished never.
    let mut done = Vec::new();
    for _ in 0..3 {
        let id = queued(&repo, 1, Priority::Interactive).await[0];
        claim_exact(&repo, "r1", id).await;
        repo.finish(id, "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
        done.push(id);
    }
    assert_eq!(repo.retention(Retention { ttl: HOUR, max_jobs: 1 }).await.unwrap(), 2);
    assert!(repo.get_meta(done[0]).await.unwrap().is_none());
    assert!(repo.get_meta(done[1]).await.unwrap().is_none());
    assert!(repo.get_meta(done[2]).await.unwrap().is_some());
    assert_eq!(repo.retention(Retention { ttl: HOUR, max_jobs: 0 }).await.unwrap(), 1);
    for &u in &unfinished {
        assert!(repo.get_meta(u).await.unwrap().is_some(), "unfinished jobs stay");
    }
    assert_eq!(repo.retention(Retention { ttl: HOUR, max_jobs: 0 }).await.unwrap(), 0);
    // A sweep: points of an unfinished sweep stay; the sweep goes with its last point.
    let (s, points) = new_sweep(&repo, 2).await;
    repo.request_cancel(unfinished[1], HOUR).await.unwrap(); // out of the way of claims
    repo.finish(unfinished[0], "r1", finish(JobState::Succeeded, HOUR)).await.unwrap();
    claim_exact(&repo, "r1", points[0]).await;
    repo.finish(points[0], "r1", finish(JobState::Succeeded, Duration::ZERO)).await.unwrap();
    repo.advance_retention_clock(STEP);
    assert_eq!(repo.retention(Retention { ttl: HOUR, max_jobs: 1000 }).await.unwrap(), 0);
    assert!(repo.get_meta(points[0]).await.unwrap().is_some(), "point of an unfinished sweep kept");
    assert_eq!(repo.retention(Retention { ttl: HOUR, max_jobs: 0 }).await.unwrap(), 2, "only the two plain jobs");
    assert!(repo.get_meta(points[0]).await.unwrap().is_some());
    assert!(repo.get_sweep(s.id).await.unwrap().is_some());
    claim_exact(&repo, "r1", points[1]).await;
    repo.finish(points[1], "r1", finish(JobState::Succeeded, Duration::ZERO)).await.unwrap();
    repo.advance_retention_clock(STEP);
    assert_eq!(repo.retention(Retention { ttl: HOUR, max_jobs: 1000 }).await.unwrap(), 2);
    assert!(repo.get_sweep(s.id).await.unwrap().is_none(), "the sweep went with its last point");
    assert!(repo.list_sweeps(&SweepFilter::default(), 10, None).await.unwrap().items.is_empty());
    assert_eq!(repo.counts().await.unwrap().values().sum::<u64>(), 0);
}

async fn probing(repo: Repo) {
    repo.probe().await.expect("probe");
    repo.probe().await.expect("probe twice");
}

async fn notices(repo: Repo) {
    let mut rx = repo.notices();
    let id = queued(&repo, 1, Priority::Normal).await[0];
    wait_notice(&mut rx, Notice::Queued).await;
    wait_notice(&mut rx, Notice::Job(id)).await;
    claim_exact(&repo, "r1", id).await;
    let mut rx = repo.notices();
    repo.request_cancel(id, HOUR).await.unwrap();
    wait_notice(&mut rx, Notice::Cancel(id)).await;
    let (s, _) = new_sweep(&repo, 1).await;
    let mut rx = repo.notices();
    repo.cancel_sweep(s.id, HOUR).await.unwrap();
    wait_notice(&mut rx, Notice::Sweep(s.id)).await;
}

async fn concurrent_claims(repo: Repo) {
    let ids: HashSet<Uuid> = queued(&repo, 200, Priority::Normal).await.into_iter().collect();
    let mut tasks = Vec::new();
    for w in 0..8 {
        let repo = repo.clone();
        tasks.push(tokio::spawn(async move {
            let owner = format!("w{w}");
            let mut mine = Vec::new();
            while let Some(c) = repo.claim(&owner, LEASE).await.expect("claim") {
                assert_eq!(c.attempt, 1, "claimed twice: {}", c.claim.job);
                mine.push(c.claim.job);
            }
            mine
        }));
    }
    let mut claimed = Vec::new();
    for t in tasks {
        claimed.extend(t.await.expect("claim task"));
    }
    assert_eq!(claimed.len(), 200, "every job claimed exactly once");
    assert_eq!(claimed.iter().copied().collect::<HashSet<_>>(), ids);
    assert_eq!(repo.counts().await.unwrap()[&JobState::Running], 200);
}

/// Every job and sweep belongs to a tenant; the listings of one tenant hold only its own, an
/// unfiltered listing (an operator's) holds every tenant's; the tenant is read back on every
/// row; idempotency keys live in their scope, so two tenants' equal keys are two jobs.
async fn tenants(repo: Repo) {
    let of = |tenant: &str, priority| NewJob { tenant: tenant.into(), ..new_job(priority) };
    let a = insert_new(&repo, of("lab-a", Priority::Normal)).await;
    let b = insert_new(&repo, of("lab-b", Priority::Normal)).await;
    let d = insert_new(&repo, new_job(Priority::Normal)).await;
    assert_eq!((a.tenant.as_str(), b.tenant.as_str(), d.tenant.as_str()), ("lab-a", "lab-b", DEFAULT_TENANT));
    assert_eq!(meta(&repo, a.id).await.tenant, "lab-a");
    assert_eq!(repo.get(b.id).await.unwrap().unwrap().meta.tenant, "lab-b");
    let list = |tenant: Option<&str>| {
        let f = JobFilter { tenant: tenant.map(str::to_string), ..JobFilter::default() };
        let repo = repo.clone();
        async move { repo.list(&f, 100, None).await.unwrap().items.iter().map(|m| m.id).collect::<Vec<_>>() }
    };
    assert_eq!(list(Some("lab-a")).await, vec![a.id]);
    assert_eq!(list(Some("lab-b")).await, vec![b.id]);
    assert_eq!(list(Some(DEFAULT_TENANT)).await, vec![d.id]);
    assert_eq!(list(Some("lab-c")).await, Vec::<Uuid>::new());
    assert_eq!(list(None).await, vec![d.id, b.id, a.id]);
    // Paging within a tenant skips the others' rows.
    let more: Vec<Uuid> = {
        let mut v = Vec::new();
        for _ in 0..3 {
            v.push(insert_new(&repo, of("lab-a", Priority::Normal)).await.id);
            insert_new(&repo, of("lab-b", Priority::Normal)).await;
        }
        v
    };
    let f = JobFilter { tenant: Some("lab-a".into()), ..JobFilter::default() };
    let p1 = repo.list(&f, 2, None).await.unwrap();
    let p2 = repo.list(&f, 2, p1.next_cursor.as_deref()).await.unwrap();
    let paged: Vec<Uuid> = p1.items.iter().chain(&p2.items).map(|m| m.id).collect();
    assert_eq!(paged, vec![more[2], more[1], more[0], a.id]);
    assert!(p2.next_cursor.is_none());
    // Idempotency keys per scope: the same key of two tenants is two jobs.
    let keyed = |tenant: &str| NewJob {
        idempotency: Some(IdempotencyKey { scope: format!("tenant:{tenant}"), key: "k".into(), fingerprint: "f".into() }),
        ..of(tenant, Priority::Normal)
    };
    let ka = insert_new(&repo, keyed("lab-a")).await;
    let kb = insert_new(&repo, keyed("lab-b")).await;
    assert_ne!(ka.id, kb.id);
    match repo.insert(keyed("lab-a"), OPEN).await.unwrap() {
        Inserted::Existing { job, same_request: true } => assert_eq!(job.id, ka.id),
        other => panic!("{other:?}"),
    }
    // Sweeps: their row and their points carry the tenant; listings filter on it.
    let sid = Uuid::new_v4();
    let points: Vec<NewJob> = (0..2).map(|i| NewJob { sweep: Some((sid, i)), ..of("lab-b", Priority::Background) }).collect();
    let s = NewSweep { id: sid, request_json: "{}".into(), parameter: "p".into(), client: None, tenant: "lab-b".into() };
    assert!(matches!(repo.insert_sweep(s, points, 100).await.unwrap(), SweepInserted::New(ref r) if r.tenant == "lab-b"));
    let (other, _) = new_sweep(&repo, 1).await;
    assert_eq!(repo.get_sweep(sid).await.unwrap().unwrap().tenant, "lab-b");
    let sweeps = |tenant: Option<&str>| {
        let f = SweepFilter { tenant: tenant.map(str::to_string), ..SweepFilter::default() };
        let repo = repo.clone();
        async move { repo.list_sweeps(&f, 10, None).await.unwrap().items.iter().map(|s| s.id).collect::<Vec<_>>() }
    };
    assert_eq!(sweeps(Some("lab-b")).await, vec![sid]);
    assert_eq!(sweeps(Some("lab-a")).await, Vec::<Uuid>::new());
    assert_eq!(sweeps(Some(DEFAULT_TENANT)).await, vec![other.id]);
    assert_eq!(sweeps(None).await, vec![other.id, sid]);
    let f = JobFilter { tenant: Some("lab-a".into()), sweep: Some(sid), ..JobFilter::default() };
    assert!(repo.list(&f, 10, None).await.unwrap().items.is_empty(), "another tenant's sweep points are not listed");
}

/// A claim made under an id the caller chose can be given back by that id alone, uncounted
/// (its transaction's answer was lost: the caller does not know whether it holds the job); a
/// claim that never committed, or whose run already ended, gives back nothing; a cancel
/// requested meanwhile makes the given-back job `cancelled`.
async fn uncertain_claims(repo: Repo) {
    let ids = queued(&repo, 3, Priority::Normal).await;
    let next = NextClaim::new("w", LEASE, 1, HOUR);
    let claim = next.claim;
    let c = repo.claim_next(next).await.unwrap().unwrap();
    assert_eq!((c.claim.job, c.claim.claim, c.attempt), (ids[0], claim, 1));
    assert_eq!(repo.release_claim(claim, HOUR).await.unwrap(), Ended::Released);
    let m = meta(&repo, ids[0]).await;
    assert_eq!((m.state, m.attempts, m.lease_owner.as_deref()), (JobState::Queued, 0, None));
    assert_eq!(repo.release_claim(claim, HOUR).await.unwrap(), Ended::Lost, "given back once");
    assert_eq!(repo.release_claim(Uuid::new_v4(), HOUR).await.unwrap(), Ended::Lost, "a claim that never committed");
    // With max_attempts 1 the job given back is claimed again: its start was not counted.
    let again = repo.claim_next(NextClaim::new("w", LEASE, 1, HOUR)).await.unwrap().unwrap();
    assert_eq!((again.claim.job, again.attempt), (ids[0], 1));
    // A cancel requested while the claim was uncertain: given back, it ends cancelled.
    let next = NextClaim::new("w", LEASE, 1, HOUR);
    let claim = next.claim;
    let c = repo.claim_next(next).await.unwrap().unwrap();
    assert!(matches!(repo.request_cancel(c.claim.job, HOUR).await.unwrap(), Some(CancelOutcome::Requested(_))));
    assert_eq!(repo.release_claim(claim, HOUR).await.unwrap(), Ended::Final(JobState::Cancelled));
    assert_eq!(meta(&repo, c.claim.job).await.state, JobState::Cancelled);
    let evs: Vec<EventKind> = all_events(&repo, ids[0]).await.iter().map(|e| e.kind).collect();
    assert_eq!(evs, vec![EventKind::State, EventKind::State, EventKind::State, EventKind::State], "queued, running, queued, running");
}

const CASES: &[(&str, Case)] = &[
    ("tenants", |r| Box::pin(tenants(r))),
    ("uncertain_claims", |r| Box::pin(uncertain_claims(r))),
    ("round_trip", |r| Box::pin(round_trip(r))),
    ("capacity", |r| Box::pin(capacity(r))),
    ("fills_to_the_last_place", |r| Box::pin(fills_to_the_last_place(r))),
    ("idempotency", |r| Box::pin(idempotency(r))),
    ("claim_order", |r| Box::pin(claim_order(r))),
    ("lease_ownership", |r| Box::pin(lease_ownership(r))),
    ("reap_and_attempts", |r| Box::pin(reap_and_attempts(r))),
    ("claim_refuses_past_max_attempts", |r| Box::pin(claim_refuses_past_max_attempts(r))),
    ("finish_writes_everything", |r| Box::pin(finish_writes_everything(r))),
    ("finish_then_claim", |r| Box::pin(finish_then_claim(r))),
    ("release_requeues", |r| Box::pin(release_requeues(r))),
    ("cancels", |r| Box::pin(cancels(r))),
    ("events_paging_and_trim", |r| Box::pin(events_paging_and_trim(r))),
    ("listing", |r| Box::pin(listing(r))),
    ("counting", |r| Box::pin(counting(r))),
    ("sweeps", |r| Box::pin(sweeps(r))),
    ("retention_rules", |r| Box::pin(retention_rules(r))),
    ("probing", |r| Box::pin(probing(r))),
    ("notices", |r| Box::pin(notices(r))),
    ("concurrent_claims", |r| Box::pin(concurrent_claims(r))),
];

/// Run every case on a fresh store from `make`; fail listing every failed case.
async fn contract<F, Fut>(backend: &str, make: F)
where
    F: Fn(&'static str) -> Fut,
    Fut: Future<Output = Repo>,
{
    let started = Instant::now();
    let mut failed = Vec::new();
    for &(name, case) in CASES {
        let repo = make(name).await;
        let t = Instant::now();
        let outcome = tokio::time::timeout(CASE_TIMEOUT, tokio::spawn(case(repo))).await;
        match outcome {
            Ok(Ok(())) => eprintln!("{backend}/{name}: ok ({:?})", t.elapsed()),
            Ok(Err(e)) => {
                eprintln!("{backend}/{name}: FAILED: {e}");
                failed.push(name);
            }
            Err(_) => {
                eprintln!("{backend}/{name}: FAILED: timed out after {CASE_TIMEOUT:?}");
                failed.push(name);
            }
        }
    }
    eprintln!("{backend}: {} cases in {:?}", CASES.len(), started.elapsed());
    assert!(failed.is_empty(), "{backend}: failed cases: {failed:?}");
}

// ---------------------------------------------------------------------------------------------
// Backends

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn contract_sqlite_memory() {
    contract("sqlite-memory", |_| async { Runs::new(SqliteDriver::store(":memory:").expect("open :memory:")) }).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn contract_sqlite_file() {
    let root = TempDir::new("sqlite");
    let root_path = root.dir().to_path_buf();
    contract("sqlite-file", move |name| {
        let dir = root_path.join(name);
        async move { Runs::new(SqliteDriver::store(dir.to_str().unwrap()).expect("open data dir")) }
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn contract_postgres() {
    let cluster = Arc::new(PgCluster::start());
    let c = cluster.clone();
    contract("postgres", move |_| {
        let url = c.url();
        async move { Runs::new(PgDriver::store(&url).await.expect("connect")) }
    })
    .await;
}

/// Results are compressed by the replica and stored in `result_lz4`, not compressed again by
/// the server, and what is read back is what was written; a result stored as text before (in
/// `result`, TOASTed with lz4 since migration 3) still reads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_results_are_stored_compressed() {
    let cluster = PgCluster::start();
    let url = cluster.url();
    let repo = Runs::new(PgDriver::store(&url).await.expect("connect"));
    let (client, conn) = tokio_postgres::connect(&url, tokio_postgres::NoTls).await.unwrap();
    tokio::spawn(conn);
    let method: Option<String> = client
        .query_one(
            "SELECT attcompression::text FROM pg_attribute WHERE attrelid = 'job_results'::regclass AND attname = 'result'",
            &[],
        )
        .await
        .unwrap()
        .get(0);
    assert_eq!(method.as_deref(), Some("l"), "lz4 on job_results.result");
    let ids = queued(&repo, 2, Priority::Normal).await;
    // As repetitive as a hovering UAV's beams: 20,000 numbers, 40 distinct.
    let big = format!("{{\"beams\":[{}]}}", (0..20_000).map(|i| format!("{:.15}", ((i % 40) as f64 * 0.7).sin())).collect::<Vec<_>>().join(","));
    for &id in &ids {
        claim_exact(&repo, "r1", id).await;
        let f = Finish { result_json: Some(big.clone()), ..finish(JobState::Succeeded, HOUR) };
        assert_eq!(repo.finish(id, "r1", f).await.unwrap(), Ended::Final(JobState::Succeeded));
        assert_eq!(repo.get(id).await.unwrap().unwrap().result_json.as_deref(), Some(big.as_str()));
    }
    let row = client
        .query_one(
            "SELECT result IS NULL, octet_length(result_lz4), pg_column_compression(result_lz4) FROM job_results WHERE job_id = $1",
            &[&ids[0].to_string()],
        )
        .await
        .unwrap();
    let (no_text, stored_bytes, server_compression): (bool, i32, Option<String>) = (row.get(0), row.get(1), row.get(2));
    assert!(no_text, "the JSON is not stored as text too");
    assert!((stored_bytes as usize) * 10 < big.len(), "{stored_bytes} bytes stored for {} of JSON", big.len());
    assert_eq!(server_compression, None, "not compressed again by the server");
    // A row as an earlier version wrote it.
    client
        .execute(
            "UPDATE job_results SET result = '{\"old\":true}', result_lz4 = NULL WHERE job_id = $1",
            &[&ids[1].to_string()],
        )
        .await
        .unwrap();
    assert_eq!(repo.get(ids[1]).await.unwrap().unwrap().result_json.as_deref(), Some(r#"{"old":true}"#));
}

#[test]
fn sqlite_data_dir_is_locked() {
    let dir = TempDir::new("lock");
    let first = SqliteDriver::open(dir.path()).expect("first open");
    match SqliteDriver::open(dir.path()) {
        Err(StoreError::Locked(detail)) => {
            assert!(detail.contains(&format!("pid {}", std::process::id())), "names the holder: {detail}")
        }
        Err(e) => panic!("expected Locked, got {e:?}"),
        Ok(_) => panic!("a second open of a locked data dir succeeded"),
    }
    drop(first);
    SqliteDriver::open(dir.path()).expect("open again once released");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn postgres_migrations_race_and_rerun() {
    let cluster = PgCluster::start();
    let url = cluster.url();
    // Replicas starting together: the advisory lock serializes the migrations.
    let tasks: Vec<_> = (0..4).map(|_| {
        let url = url.clone();
        tokio::spawn(async move { PgDriver::store(&url).await })
    }).collect();
    let mut repos = Vec::new();
    for t in tasks {
        repos.push(t.await.unwrap().expect("connect while others migrate"));
    }
    let repos: Vec<Repo> = repos.into_iter().map(Runs::new).collect();
    let a: Repo = repos[0].clone();
    let b: Repo = repos[1].clone();
    let id = insert_new(&a, new_job(Priority::Normal)).await.id;
    assert_eq!(meta(&b, id).await.state, JobState::Queued, "replicas share the store");
    // Notices cross replicas.
    let mut rx = b.notices();
    let run = claim_exact(&a, "r1", id).await.claim;
    a.request_cancel(id, HOUR).await.unwrap();
    wait_notice(&mut rx, Notice::Cancel(id)).await;
    assert_eq!(b.store.heartbeat(run, LEASE).await.unwrap(), Owned::Yes { cancel_requested: true });
    // Admission and claims hold across replicas, not just across one pool's connections.
    let adm = Admission { queue_capacity: 6, per_client: 100 }; // nothing queued yet
    let tasks: Vec<_> = (0..24)
        .map(|i| {
            let r: Repo = repos[i % repos.len()].clone();
            tokio::spawn(async move { r.insert(client_job("x"), adm).await.unwrap() })
        })
        .collect();
    let mut new = 0;
    for t in tasks {
        new += matches!(t.await.unwrap(), Inserted::New(_)) as usize;
    }
    assert_eq!(new, 6, "queue capacity holds cluster-wide");
    let tasks: Vec<_> = (0..8)
        .map(|i| {
            let r: Repo = repos[i % repos.len()].clone();
            tokio::spawn(async move {
                let mut mine = Vec::new();
                while let Some(c) = r.claim(&format!("replica{i}"), LEASE).await.unwrap() {
                    mine.push(c.claim.job);
                }
                mine
            })
        })
        .collect();
    let mut claimed = Vec::new();
    for t in tasks {
        claimed.extend(t.await.unwrap());
    }
    assert_eq!(claimed.len(), 6);
    assert_eq!(claimed.iter().collect::<HashSet<_>>().len(), 6, "no job claimed by two replicas");
    // A key-value connection string over the unix socket works too.
    let via_socket = PgDriver::store(&cluster.socket_url_for(url.rsplit('/').next().unwrap())).await.expect("unix socket");
    assert_eq!(via_socket.get_meta(id).await.unwrap().unwrap().state, JobState::Running);
    drop(via_socket);
    // One LISTEN connection per repo, gone (no leaked task) once the repo is dropped.
    let (admin, conn) = tokio_postgres::connect(&url, tokio_postgres::NoTls).await.expect("admin connection");
    tokio::spawn(conn);
    // Inserts take no cluster-wide lock (issue 16: each took one advisory lock): under four
    // concurrent submitters no advisory lock is ever held.
    let inserters: Vec<_> = (0..4)
        .map(|i| {
            let r: Repo = repos[i].clone();
            tokio::spawn(async move {
                for _ in 0..50 {
                    r.insert(client_job(&format!("c{i}")), Admission { queue_capacity: 1000, per_client: 100 }).await.unwrap();
                }
            })
        })
        .collect();
    let mut samples = 0;
    while !inserters.iter().all(|t| t.is_finished()) {
        let row = admin.query_one("SELECT COUNT(*) FROM pg_locks WHERE locktype = 'advisory'", &[]).await.unwrap();
        assert_eq!(row.get::<_, i64>(0), 0, "an insert holds an advisory lock");
        samples += 1;
    }
    for t in inserters {
        t.await.unwrap();
    }
    assert!(samples > 10, "the inserts were over before they could be watched ({samples} samples)");
    let listeners = || async {
        let row = admin
            .query_one(
                "SELECT COUNT(*) FROM pg_stat_activity WHERE datname = current_database() AND query ILIKE 'LISTEN%'",
                &[],
            )
            .await
            .unwrap();
        row.get::<_, i64>(0)
    };
    assert_eq!(listeners().await, 4);
    drop((a, b));
    drop(repos);
    let deadline = Instant::now() + Duration::from_secs(5);
    while listeners().await != 0 {
        assert!(Instant::now() < deadline, "LISTEN connections outlived their repos");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let again = PgDriver::store(&url).await.expect("reconnect: migrations already applied");
    assert_eq!(listeners().await, 1);
    // A row that does not decode is Corrupt, naming the store; never a None.
    admin.execute("UPDATE jobs SET state = 'exploded' WHERE id = $1", &[&id.to_string()]).await.unwrap();
    match again.get_meta(id).await {
        Err(StoreError::Corrupt { store: "postgres", detail }) => assert!(detail.contains("exploded"), "{detail}"),
        other => panic!("expected Corrupt, got {other:?}"),
    }
    assert!(matches!(again.get(id).await, Err(StoreError::Corrupt { .. })));
    assert!(matches!(again.list(&JobFilter::default(), 1000, None).await, Err(StoreError::Corrupt { .. })));
    admin.execute("UPDATE jobs SET state = 'running' WHERE id = $1", &[&id.to_string()]).await.unwrap();
    assert_eq!(again.get_meta(id).await.unwrap().unwrap().state, JobState::Running);
    // A bad URL and a closed port are errors, not hangs.
    assert!(matches!(PgDriver::store("not a url ===").await, Err(StoreError::Unavailable { .. })));
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let t = Instant::now();
    let r = PgDriver::store(&format!("postgres://postgres@127.0.0.1:{closed}/x")).await;
    assert!(matches!(r, Err(StoreError::Unavailable { store: "postgres", .. })), "{:?}", r.err());
    assert!(t.elapsed() < Duration::from_secs(15));
}

/// PostgreSQL stopped mid-run: every call answers `Unavailable` in bounded time; once it is
/// back, calls succeed again, the data is intact and the LISTEN connection is restored.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn postgres_down_and_back() {
    let mut cluster = PgCluster::start();
    let url = cluster.url();
    let repo: Repo = Runs::new(PgDriver::store(&url).await.expect("connect"));
    let kept = insert_new(&repo, new_job(Priority::Normal)).await.id;
    let running = insert_new(&repo, new_job(Priority::Interactive)).await.id;
    claim_exact(&repo, "r1", running).await;
    let (s, _) = new_sweep(&repo, 1).await;

    tokio::task::block_in_place(|| cluster.stop());
    let bound = Duration::from_secs(15);
    let t = Instant::now();
    macro_rules! down {
        ($call:expr) => {{
            let t = Instant::now();
            match tokio::time::timeout(bound, $call).await {
                Ok(Err(StoreError::Unavailable { store: "postgres", .. })) => {}
                Ok(other) => panic!("{}: expected Unavailable, got {:?}", stringify!($call), other.map(|_| ())),
                Err(_) => panic!("{}: hung for {bound:?}", stringify!($call)),
            }
            assert!(t.elapsed() < bound);
        }};
    }
    down!(repo.insert(new_job(Priority::Normal), OPEN));
    down!(repo.claim("r1", LEASE));
    down!(repo.heartbeat(running, "r1", LEASE));
    down!(repo.progress(running, "r1", &[progress(1)]));
    down!(repo.finish(running, "r1", finish(JobState::Succeeded, HOUR)));
    down!(repo.release(running, "r1", None));
    down!(repo.request_cancel(kept, HOUR));
    down!(repo.reap(3, HOUR, false));
    down!(repo.get(kept));
    down!(repo.get_meta(kept));
    down!(repo.list(&JobFilter::default(), 10, None));
    down!(repo.events_after(kept, 0, 10));
    down!(repo.counts());
    down!(sweep(&repo, 1, 10));
    down!(repo.get_sweep(s.id));
    down!(repo.sweep_points(s.id, true));
    down!(repo.list_sweeps(&SweepFilter::default(), 10, None));
    down!(repo.cancel_sweep(s.id, HOUR));
    down!(repo.retention(Retention { ttl: HOUR, max_jobs: 10 }));
    down!(repo.probe());
    eprintln!("20 calls while down took {:?}", t.elapsed());

    let mut rx = repo.notices();
    tokio::task::block_in_place(|| cluster.start_again());
    // Back: within a bounded time every call works (a pooled connection may fail once).
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match repo.probe().await {
            Ok(()) => break,
            Err(e) if Instant::now() < deadline => {
                assert!(e.is_unavailable(), "{e:?}");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("store not back after restart: {e:?}"),
        }
    }
    // The LISTEN connection reconnected and said so, in a notice that wakes a waiter on any
    // job and idle workers (issue 16: it sent `Queued`, which woke the workers only, and
    // SSE and long-poll waiters sat until their next poll).
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        match tokio::time::timeout(deadline.saturating_duration_since(Instant::now()), rx.recv()).await {
            Ok(Ok(n)) if n.wakes_job(kept) => {
                assert!(n.wakes_workers() && n.wakes_sweep(s.id), "{n:?}");
                break;
            }
            Ok(_) => continue,
            Err(_) => panic!("no notice waking the waiters of job {kept} within 20 s of the reconnect"),
        }
    }
    assert_eq!(meta(&repo, kept).await.state, JobState::Queued, "data intact");
    assert_eq!(meta(&repo, running).await.lease_owner.as_deref(), Some("r1"));
    assert_eq!(repo.heartbeat(running, "r1", LEASE).await.unwrap(), Owned::Yes { cancel_requested: false });
    assert!(repo.get_sweep(s.id).await.unwrap().is_some());
    let mut rx = repo.notices();
    let id = insert_new(&repo, new_job(Priority::Normal)).await.id;
    wait_notice(&mut rx, Notice::Job(id)).await;
    assert_eq!(repo.counts().await.unwrap()[&JobState::Queued], 3);
}
