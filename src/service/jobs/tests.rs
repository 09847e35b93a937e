//! The worker pool driven against a real SQLite store: claims with outcomes, claims ahead,
//! hand-backs at shutdown, lost answers and lost claims.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use uuid::Uuid;

use super::*;
use crate::service::repo::sqlite::SqliteDriver;
use crate::service::repo::{Admission, Ended, JobMeta, NewJob, Notice, Owned, Store, StoreError};
use crate::service::telemetry::Metrics;

/// A pool without worker threads: the tests drive its runs.
fn pool(rt: &tokio::runtime::Runtime, store: &Store, lease: Duration) -> Arc<WorkerPool> {
    pool_of(rt, store, lease, 0)
}

fn job(scenario: &str) -> NewJob {
    let scenario = crate::model::parse_scenario(scenario).unwrap();
    NewJob::for_test(serde_json::to_string(&scenario).unwrap())
}

/// Long enough that running it instead of stopping it would take seconds.
const LONG: &str = r#"{"time": {"slots": 200}, "uav": {"tx_antennas": 32}, "channel": {"model": "rician"},
    "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12,
               "upper_bound": false, "time_limit_s": 3}}"#;

const SHORT: &str = r#"{"channel": {"model": "los"}, "time": {"slots": 10}, "solver": {"upper_bound": false}}"#;

/// A worker going from job to job claims the next one in the transaction that writes the
/// outcome (one commit per job); once its replica stops claiming, it writes the outcome
/// alone and the queue keeps the rest.
#[test]
fn a_run_claims_the_next_job_with_its_outcome_until_the_replica_stops_claiming() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let store = SqliteDriver::store(":memory:").unwrap();
    let pool = pool(&rt, &store, Duration::from_secs(30));
    let ids: Vec<Uuid> = (0..3)
        .map(|_| {
            let j = job(SHORT);
            let id = j.id;
            rt.block_on(store.insert(j, Admission { queue_capacity: 8, per_client: 8 })).unwrap();
            id
        })
        .collect();
    let first = rt.block_on(store.claim("replica-a", Duration::from_secs(30), 3, Duration::from_secs(60))).unwrap().unwrap();
    assert_eq!(first.claim.job, ids[0]);

    let (ended, next) = pool.run(rt.handle(), first);
    assert_eq!(ended, Ended::Final(JobState::Succeeded));
    let next = next.expect("the second job, claimed with the first's outcome");
    assert_eq!((next.claim.job, next.attempt), (ids[1], 1));
    let second = rt.block_on(store.get(ids[1])).unwrap().unwrap().meta;
    assert_eq!((second.state, second.lease_owner.as_deref()), (JobState::Running, Some("replica-a")));
    assert!(rt.block_on(store.get(ids[0])).unwrap().unwrap().result_json.is_some());

    pool.stop_claiming.cancel();
    let (ended, after) = pool.run(rt.handle(), next);
    assert_eq!(ended, Ended::Final(JobState::Succeeded), "a claim taken before the stop still runs to its end");
    assert!(after.is_none(), "nothing claimed once the replica stops claiming");
    let third = rt.block_on(store.get(ids[2])).unwrap().unwrap().meta;
    assert_eq!((third.state, third.attempts), (JobState::Queued, 0));
    assert!(pool.registry().is_empty());
}

/// A driver whose every third transaction commits and then reports an error, as when a
/// restart cuts the connection after COMMIT was sent: the caller never learns that it did.
struct LosesAnswers {
    inner: Arc<SqliteDriver>,
    txs: AtomicUsize,
}

#[async_trait::async_trait]
impl crate::service::repo::driver::Driver for LosesAnswers {
    fn name(&self) -> &'static str {
        "sqlite"
    }

    async fn run(&self, mode: crate::service::repo::driver::Mode, work: crate::service::repo::driver::Work) -> Result<(), StoreError> {
        self.inner.run(mode, work).await?;
        if mode == crate::service::repo::driver::Mode::Tx && self.txs.fetch_add(1, Ordering::SeqCst) % 3 == 1 {
            return Err(StoreError::Unavailable { store: "sqlite", detail: "the COMMIT's answer was lost".into() });
        }
        Ok(())
    }

    fn notices(&self) -> tokio::sync::broadcast::Receiver<Notice> {
        self.inner.notices()
    }

    fn exclusive(&self) -> bool {
        false
    }
}

/// Issue 30, finding 4: a claim whose commit's answer was lost was left to its lease and
/// counted as a crash. With every third transaction's answer lost (claims, and outcomes with
/// the next claim), a worker with `max_attempts` 1 still runs every job to `succeeded`, each
/// with one counted start, long before any lease (30 s) could expire: the claims it could
/// not be sure of are given back uncounted.
#[test]
fn a_claim_whose_commit_answer_was_lost_is_given_back_uncounted() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let inner = SqliteDriver::open(":memory:").unwrap();
    let store = Store::new(Arc::new(LosesAnswers { inner, txs: AtomicUsize::new(0) }));
    let ids = queue(&rt, &store, &[SHORT; 24]);
    let config = PoolConfig {
        workers: 1,
        lease: Duration::from_secs(30),
        ttl: Duration::from_secs(3600),
        max_attempts: 1,
        max_time_limit_s: 600.0,
        cores: 1,
    };
    let health = Arc::new(StoreHealth::default());
    let pool = rt.block_on(async { WorkerPool::start(store.clone(), "replica-a".into(), config, health, Arc::new(Metrics::default())) });
    for id in &ids {
        let m = wait_for(&rt, &store, *id, Duration::from_secs(20), "finished", |m| m.state.is_terminal());
        assert_eq!((m.state, m.attempts), (JobState::Succeeded, 1), "{m:?}");
    }
    pool.abort();
}

fn pool_of(rt: &tokio::runtime::Runtime, store: &Store, lease: Duration, workers: usize) -> Arc<WorkerPool> {
    let config = PoolConfig {
        workers,
        lease,
        ttl: Duration::from_secs(3600),
        max_attempts: 3,
        max_time_limit_s: 600.0,
        cores: 1,
    };
    let health = Arc::new(StoreHealth::default());
    rt.block_on(async { WorkerPool::start(store.clone(), "replica-a".into(), config, health, Arc::new(Metrics::default())) })
}

/// Insert jobs in this order (the claim order).
fn queue(rt: &tokio::runtime::Runtime, store: &Store, scenarios: &[&str]) -> Vec<Uuid> {
    scenarios
        .iter()
        .map(|sc| {
            let j = job(sc);
            let id = j.id;
            rt.block_on(store.insert(j, Admission { queue_capacity: 64, per_client: 64 })).unwrap();
            id
        })
        .collect()
}

fn wait_for(rt: &tokio::runtime::Runtime, store: &Store, id: Uuid, within: Duration, what: &str, pred: impl Fn(&JobMeta) -> bool) -> JobMeta {
    let t = Instant::now();
    loop {
        let m = rt.block_on(store.get_meta(id)).unwrap().unwrap();
        if pred(&m) {
            return m;
        }
        assert!(t.elapsed() < within, "{what}: not within {within:?}; job is {m:?}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn states(rt: &tokio::runtime::Runtime, store: &Store, id: Uuid) -> Vec<String> {
    rt.block_on(store.events_after(id, 0, 1000))
        .unwrap()
        .iter()
        .filter(|e| e.kind == crate::service::repo::EventKind::State)
        .map(|e| serde_json::from_str::<serde_json::Value>(&e.data).unwrap()["state"].as_str().unwrap().to_string())
        .collect()
}

/// About 1.5 s on one core, its time limit.
const MEDIUM: &str = r#"{"time": {"slots": 200}, "uav": {"tx_antennas": 32}, "channel": {"model": "rician"},
    "solver": {"algorithm": "ao", "max_iterations": 100000, "tolerance": 1e-12,
               "upper_bound": false, "time_limit_s": 1.5}}"#;

/// A worker whose solves are short claims its next job while the current one solves: job
/// k + 1 is claimed (its `started_at`, the claim's database time) before job k is written
/// (`finished_at`), which a claim made in the transaction of k's outcome never is. Every
/// job still runs once, its events in order.
#[test]
fn short_jobs_are_claimed_ahead_while_the_one_before_solves() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let store = SqliteDriver::store(":memory:").unwrap();
    let ids = queue(&rt, &store, &[SHORT; 16]);
    let pool = pool_of(&rt, &store, Duration::from_secs(30), 1);
    let last = *ids.last().unwrap();
    wait_for(&rt, &store, last, Duration::from_secs(60), "the queue drains", |m| m.state.is_terminal());
    let metas: Vec<JobMeta> = ids.iter().map(|&id| rt.block_on(store.get_meta(id)).unwrap().unwrap()).collect();
    for (m, &id) in metas.iter().zip(&ids) {
        assert_eq!((m.state, m.attempts), (JobState::Succeeded, 1), "{m:?}");
        assert_eq!(states(&rt, &store, id), ["queued", "running", "succeeded"], "one run, in order");
    }
    let ahead = metas.windows(2).filter(|w| w[1].started_at.unwrap() < w[0].finished_at.unwrap()).count();
    assert!(ahead >= metas.len() / 2, "claimed before the one before was written: {ahead} of {}", metas.len() - 1);
    pool.shutdown(Duration::from_secs(5));
}

/// One worker draining (short, `middle`, short), once the third is claimed ahead while
/// `middle` solves.
fn holding_one_ahead(middle: &str) -> (tokio::runtime::Runtime, Store, Vec<Uuid>, Arc<WorkerPool>) {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let store = SqliteDriver::store(":memory:").unwrap();
    let ids = queue(&rt, &store, &[SHORT, middle, SHORT]);
    let pool = pool_of(&rt, &store, Duration::from_secs(30), 1);
    wait_for(&rt, &store, ids[2], Duration::from_secs(10), "claimed ahead", |m| m.state == JobState::Running);
    (rt, store, ids, pool)
}

/// A job claimed ahead of a long one is given back to the queue once it has waited its
/// longest, uncounted, and runs after the long one.
#[test]
fn a_job_claimed_ahead_is_given_back_uncounted_behind_a_long_one() {
    let (rt, store, ids, pool) = holding_one_ahead(MEDIUM);
    let back = wait_for(&rt, &store, ids[2], AHEAD_MAX_HOLD * 3, "given back", |m| m.state == JobState::Queued);
    assert_eq!(back.attempts, 0, "a hand-back does not count");
    assert_eq!(rt.block_on(store.get_meta(ids[1])).unwrap().unwrap().state, JobState::Running, "the long one still runs");
    let done = wait_for(&rt, &store, ids[2], Duration::from_secs(30), "run after the long one", |m| m.state.is_terminal());
    assert_eq!((done.state, done.attempts), (JobState::Succeeded, 1));
    assert_eq!(states(&rt, &store, ids[2]), ["queued", "running", "queued", "running", "succeeded"]);
    pool.shutdown(Duration::from_secs(5));
}

/// A `DELETE` of a job claimed ahead ends it `cancelled` when it is given back, without a run.
#[test]
fn a_job_claimed_ahead_and_cancelled_ends_cancelled_without_running() {
    let (rt, store, ids, pool) = holding_one_ahead(MEDIUM);
    let asked = rt.block_on(store.request_cancel(ids[2], Duration::from_secs(60))).unwrap().unwrap();
    assert!(matches!(asked, crate::service::repo::CancelOutcome::Requested(_)), "{asked:?}");
    let done = wait_for(&rt, &store, ids[2], AHEAD_MAX_HOLD * 3, "cancelled", |m| m.state.is_terminal());
    assert_eq!(done.state, JobState::Cancelled);
    assert!(rt.block_on(store.get(ids[2])).unwrap().unwrap().result_json.is_none(), "it never ran");
    pool.shutdown(Duration::from_secs(5));
}

/// At shutdown, a job claimed ahead goes back to the queue uncounted, as the run it waited
/// behind does.
#[test]
fn a_shutdown_gives_a_job_claimed_ahead_back_uncounted() {
    let (rt, store, ids, pool) = holding_one_ahead(LONG);
    pool.shutdown(Duration::ZERO);
    for &id in &ids[1..] {
        let m = rt.block_on(store.get_meta(id)).unwrap().unwrap();
        assert_eq!((m.state, m.attempts, m.lease_owner.as_deref()), (JobState::Queued, 0, None), "{m:?}");
    }
    assert!(pool.registry().is_empty());
}

/// Regression (CI, stop 13): a worker that claimed a job just before the grace ran out but
/// registered it just after was not preempted, and shutdown waited for the whole solve.
/// Here the claim lands after the preemption: the job must not run, and goes back to the
/// queue; a hand-back is not a crash, so its start does not count.
#[test]
fn a_job_registered_after_the_preemption_goes_straight_back_to_the_queue() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let store = SqliteDriver::store(":memory:").unwrap();
    let pool = pool(&rt, &store, Duration::from_secs(30));
    let j = job(LONG);
    let id = j.id;
    rt.block_on(store.insert(j, Admission { queue_capacity: 8, per_client: 8 })).unwrap();
    let claimed = rt.block_on(store.claim("replica-a", Duration::from_secs(30), 3, Duration::from_secs(60))).unwrap().unwrap();

    pool.preempt_all();
    let t = Instant::now();
    let (ended, next) = pool.run(rt.handle(), claimed);
    assert_eq!(ended, Ended::Released);
    assert!(next.is_none(), "nothing claimed after a hand-back");
    assert!(t.elapsed() < Duration::from_secs(2), "it ran: {:?}", t.elapsed());

    let job = rt.block_on(store.get(id)).unwrap().unwrap();
    assert_eq!(job.meta.state, JobState::Queued, "back in the queue, not run");
    assert_eq!(job.meta.attempts, 0, "a graceful hand-back does not count as an attempt");
    assert!(job.result_json.is_none());
    assert!(pool.registry().is_empty());
}

/// Defects 2 and 6 (issue 16): the same replica re-claimed a job that was reaped from under
/// a run it still ran; both runs passed the owner check (the owner was the process), and
/// the stale one wrote progress and the result. Now every write names the claim: the stale
/// run writes nothing, and says so (it used to log `job finished state="cancelled"`).
#[test]
fn a_run_whose_claim_was_reaped_writes_nothing_and_says_so() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let store = SqliteDriver::store(":memory:").unwrap();
    // A lease shorter than the solve, and no heartbeat before it expires.
    let lease = Duration::from_millis(300);
    let pool = pool(&rt, &store, lease);
    let j = job(LONG);
    let id = j.id;
    rt.block_on(store.insert(j, Admission { queue_capacity: 8, per_client: 8 })).unwrap();
    let claimed = rt.block_on(store.claim("replica-a", lease, 3, Duration::from_secs(60))).unwrap().unwrap();
    // The job is reaped (as another replica would once the lease looked expired) and claimed
    // again by this same replica, while the first run still solves.
    let s = store.clone();
    let thief = rt.spawn(async move {
        tokio::time::sleep(Duration::from_millis(600)).await;
        let reaped = s.reap(3, Duration::from_secs(60), true).await.unwrap();
        assert_eq!(reaped.requeued, vec![id]);
        s.claim("replica-a", Duration::from_secs(60), 3, Duration::from_secs(60)).await.unwrap().unwrap()
    });
    let t = Instant::now();
    let (ended, next) = pool.run(rt.handle(), claimed);
    assert_eq!(ended, Ended::Lost, "the stale run wrote nothing");
    assert!(next.is_none(), "the only job is the second run's");
    assert!(t.elapsed() < Duration::from_secs(2), "it stopped once it saw its claim gone: {:?}", t.elapsed());
    let second = rt.block_on(thief).unwrap();
    let full = rt.block_on(store.get(id)).unwrap().unwrap();
    assert_eq!(full.meta.state, JobState::Running, "still the second run's");
    assert_eq!(full.meta.lease_owner.as_deref(), Some("replica-a"), "the same replica holds it again");
    assert_eq!(full.meta.attempts, 2, "the reaped start counts");
    assert!(full.result_json.is_none(), "no result from the stale run");
    let events = rt.block_on(store.events_after(id, 0, 1000)).unwrap();
    let after_second_start = events.iter().rposition(|e| e.data.contains("running")).unwrap();
    assert_eq!(after_second_start, events.len() - 1, "nothing after the second start: {events:?}");
    assert_eq!(rt.block_on(store.heartbeat(second.claim, lease)).unwrap(), Owned::Yes { cancel_requested: false });
}
