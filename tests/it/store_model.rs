//! The job lifecycle against a small reference model (proptest-state-machine), on every backend:
//! SQLite in memory, SQLite in a data dir, PostgreSQL (a throwaway cluster, a fresh database per
//! case).
//!
//! Random interleavings of submit, claim, heartbeat, progress and finish, release (a shutdown's
//! hand-back), cancel, lease expiry and reap, from two owners whose workers claim side by side
//! (two live runs of one owner are told apart only by their claims). After every step every job's state, attempts,
//! cancel flag and result match the model, and:
//! * at most one claim of a job is live: the running job is held by its model run's owner, and
//!   every write with any other claim is refused and changes nothing (no write from a dead claim);
//! * a finished job never changes again, and at the end every acknowledged job has ended in
//!   exactly one final state (its last event is its one `done`);
//! * an attempt is counted only for a crash: a claim counts a start, a hand-back takes it back,
//!   a reaped run keeps it, and a job past the claimant's `max_attempts` fails.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use isac_uav::service::jobs::{JobState, Progress};
use isac_uav::service::repo::postgres::PgDriver;
use isac_uav::service::repo::sqlite::SqliteDriver;
use isac_uav::service::repo::*;
use isac_uav::solver::Status;
use proptest::prelude::*;
use proptest::test_runner::TestRunner;
use proptest_state_machine::{ReferenceStateMachine, StateMachineTest};
use tokio::runtime::Runtime;
use uuid::Uuid;

use crate::helpers::TempDir;
use crate::helpers::pg::PgCluster;

const HOUR: Duration = Duration::from_secs(3600);
/// A short lease is over by the next reap (which first waits [`EXPIRY_WAIT`]).
const SHORT_LEASE: Duration = Duration::from_millis(2);
const EXPIRY_WAIT: Duration = Duration::from_millis(12);
const OWNERS: usize = 2;
const OPEN: Admission = Admission { queue_capacity: 10_000, per_client: 10_000 };

// ---------------------------------------------------------------------------------------------
// The reference model

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum How {
    /// The solver finished by itself.
    Solved,
    /// The solver crashed.
    Crashed,
    /// A user's cancel stopped it (best so far).
    UserStop,
    /// A shutdown stopped it before it had a result: a hand-back.
    Shutdown,
    /// A shutdown came after the solver had finished.
    LateShutdown,
}

#[derive(Debug, Clone)]
enum Step {
    Submit,
    /// A claim by a worker of `owner`; an owner's workers share its name, so two live runs of
    /// one owner differ only in their claims.
    Claim { owner: usize, short: bool, max_attempts: u32 },
    Heartbeat { run: usize },
    Progress { run: usize, n: usize },
    /// The run ends; with `next` (short lease, max attempts) its owner claims the next job in
    /// the same transaction, as a worker going from job to job does.
    Finish { run: usize, how: How, next: Option<(bool, u32)> },
    Cancel { job: usize },
    /// Short leases run out, then a reaper with this `max_attempts` runs.
    Reap { max_attempts: u32 },
}

#[derive(Debug, Clone, PartialEq)]
struct MJob {
    state: JobState,
    attempts: u32,
    cancel: bool,
    result: bool,
    run: Option<usize>,
}

#[derive(Debug, Clone, PartialEq)]
struct MRun {
    job: usize,
    owner: usize,
    short: bool,
    live: bool,
}

#[derive(Debug, Clone, Default, PartialEq)]
struct Model {
    jobs: Vec<MJob>,
    runs: Vec<MRun>,
}

impl Model {
    /// Oldest queued first; one already started `max_attempts` times fails instead.
    fn claim(&mut self, owner: usize, short: bool, max_attempts: u32) {
        while let Some(j) = self.jobs.iter().position(|j| j.state == JobState::Queued) {
            if self.jobs[j].attempts >= max_attempts {
                self.finish(j, JobState::Failed, false);
                continue;
            }
            self.runs.push(MRun { job: j, owner, short, live: true });
            let job = &mut self.jobs[j];
            job.attempts += 1;
            job.state = JobState::Running;
            job.run = Some(self.runs.len() - 1);
            break;
        }
    }

    fn end_run(&mut self, run: usize) {
        self.runs[run].live = false;
        let j = self.runs[run].job;
        self.jobs[j].run = None;
    }

    fn finish(&mut self, job: usize, state: JobState, result: bool) {
        let j = &mut self.jobs[job];
        j.state = state;
        j.result = result;
        if state == JobState::Cancelled {
            j.cancel = true;
        }
    }
}

struct Lifecycle;

impl ReferenceStateMachine for Lifecycle {
    type State = Model;
    type Transition = Step;

    fn init_state() -> BoxedStrategy<Model> {
        Just(Model::default()).boxed()
    }

    fn transitions(state: &Model) -> BoxedStrategy<Step> {
        let claim = (0..OWNERS, any::<bool>(), 1u32..=3)
            .prop_map(|(owner, short, max_attempts)| Step::Claim { owner, short, max_attempts });
        let reap = (1u32..=3).prop_map(|max_attempts| Step::Reap { max_attempts });
        let mut options: Vec<(u32, BoxedStrategy<Step>)> =
            vec![(3, Just(Step::Submit).boxed()), (4, claim.boxed()), (1, reap.boxed())];
        if !state.runs.is_empty() {
            let runs = state.runs.len();
            let how = prop_oneof![
                3 => Just(How::Solved),
                1 => Just(How::Crashed),
                1 => Just(How::UserStop),
                1 => Just(How::Shutdown),
                1 => Just(How::LateShutdown),
            ];
            options.push((1, (0..runs).prop_map(|run| Step::Heartbeat { run }).boxed()));
            options.push((1, (0..runs, 1usize..4).prop_map(|(run, n)| Step::Progress { run, n }).boxed()));
            let next = proptest::option::of((any::<bool>(), 1u32..=3));
            options.push((4, (0..runs, how, next).prop_map(|(run, how, next)| Step::Finish { run, how, next }).boxed()));
        }
        if !state.jobs.is_empty() {
            options.push((1, (0..state.jobs.len()).prop_map(|job| Step::Cancel { job }).boxed()));
        }
        proptest::strategy::Union::new_weighted(options).boxed()
    }

    fn preconditions(state: &Model, step: &Step) -> bool {
        match step {
            Step::Heartbeat { run } | Step::Progress { run, .. } | Step::Finish { run, .. } => *run < state.runs.len(),
            Step::Cancel { job } => *job < state.jobs.len(),
            _ => true,
        }
    }

    fn apply(mut m: Model, step: &Step) -> Model {
        match *step {
            Step::Submit => m.jobs.push(MJob { state: JobState::Queued, attempts: 0, cancel: false, result: false, run: None }),
            Step::Claim { owner, short, max_attempts } => m.claim(owner, short, max_attempts),
            Step::Heartbeat { .. } | Step::Progress { .. } => {}
            Step::Finish { run, how, next } => {
                let mut released = false;
                if m.runs[run].live {
                    let j = m.runs[run].job;
                    let cancelled = m.jobs[j].cancel;
                    m.end_run(run);
                    match how {
                        How::Crashed => m.finish(j, JobState::Failed, false),
                        _ if cancelled || how == How::UserStop => m.finish(j, JobState::Cancelled, how != How::Shutdown),
                        How::Shutdown => {
                            m.jobs[j].state = JobState::Queued;
                            m.jobs[j].attempts -= 1;
                            released = true;
                        }
                        _ => m.finish(j, JobState::Succeeded, true),
                    }
                }
                // A run given back is its replica's shutdown: it takes nothing more.
                if let (Some((short, max_attempts)), false) = (next, released) {
                    let owner = m.runs[run].owner;
                    m.claim(owner, short, max_attempts);
                }
            }
            Step::Cancel { job } => match m.jobs[job].state {
                JobState::Queued => m.finish(job, JobState::Cancelled, false),
                JobState::Running => m.jobs[job].cancel = true,
                _ => {}
            },
            Step::Reap { max_attempts } => {
                for run in 0..m.runs.len() {
                    if m.runs[run].live && m.runs[run].short {
                        let j = m.runs[run].job;
                        m.end_run(run);
                        if m.jobs[j].attempts >= max_attempts {
                            m.finish(j, JobState::Failed, false);
                        } else {
                            m.jobs[j].state = JobState::Queued;
                        }
                    }
                }
            }
        }
        m
    }
}

// ---------------------------------------------------------------------------------------------
// The system under test

trait Backend: 'static {
    const NAME: &'static str;
    fn open(rt: &Runtime) -> (Store, Option<TempDir>);
}

struct Memory;
struct File;
struct Postgres;

impl Backend for Memory {
    const NAME: &'static str = "sqlite-memory";
    fn open(_: &Runtime) -> (Store, Option<TempDir>) {
        (SqliteDriver::store(":memory:").expect("open :memory:"), None)
    }
}

impl Backend for File {
    const NAME: &'static str = "sqlite-file";
    fn open(_: &Runtime) -> (Store, Option<TempDir>) {
        let dir = TempDir::new("model");
        (SqliteDriver::store(dir.path()).expect("open a data dir"), Some(dir))
    }
}

/// The cluster of the PostgreSQL run (each case gets a fresh database in it).
static CLUSTER: Mutex<Option<Arc<PgCluster>>> = Mutex::new(None);

impl Backend for Postgres {
    const NAME: &'static str = "postgres";
    fn open(rt: &Runtime) -> (Store, Option<TempDir>) {
        let url = CLUSTER.lock().unwrap().as_ref().expect("the cluster is up").url();
        (rt.block_on(PgDriver::store(&url)).expect("connect"), None)
    }
}

/// A job as the store shows it: its row, its result and every event.
type Snapshot = (JobFull, Vec<StoredEvent>);

struct Sut {
    rt: Runtime,
    store: Option<Store>,
    _dir: Option<TempDir>,
    ids: Vec<Uuid>,
    claims: Vec<ClaimRef>,
    /// Each finished job as it was when it finished.
    finished: Vec<Option<Snapshot>>,
    /// The model before the step being applied.
    before: Model,
}

impl Sut {
    fn store(&self) -> &Store {
        self.store.as_ref().unwrap()
    }

    fn snapshot(&self, job: usize) -> Snapshot {
        let id = self.ids[job];
        self.rt.block_on(async {
            let full = self.store().get(id).await.unwrap().expect("an acknowledged job exists");
            let events = self.store().events_after(id, 0, 100_000).await.unwrap();
            (full, events)
        })
    }

    /// The invariants, after every step (a finished job is recorded when it is first seen).
    fn check(&mut self, model: &Model) {
        let sut = self;
        for (j, mj) in model.jobs.iter().enumerate() {
            let (full, events) = sut.snapshot(j);
            let m = &full.meta;
            assert_eq!((m.state, m.attempts), (mj.state, mj.attempts), "job {j}: state and attempts {:?}", mj);
            match mj.run {
                Some(run) => {
                    assert_eq!(m.state, JobState::Running);
                    assert_eq!(m.lease_owner, Some(owner_name(model.runs[run].owner)), "job {j} is held by its one live run");
                    assert_eq!(m.cancel_requested, mj.cancel, "job {j}: cancel flag");
                }
                None => assert!(m.lease_owner.is_none(), "job {j}: no live run, yet held by {:?}", m.lease_owner),
            }
            // At most one live claim per job in the model too.
            assert!(model.runs.iter().filter(|r| r.live && r.job == j).count() <= 1);
            let dones = events.iter().filter(|e| e.kind == EventKind::Done).count();
            if mj.state.is_terminal() {
                assert_eq!(full.result_json.is_some(), mj.result, "job {j}: result");
                assert_eq!(dones, 1, "job {j}: one done");
                assert_eq!(events.last().map(|e| e.kind), Some(EventKind::Done), "job {j}: done is the last event");
                if mj.state == JobState::Failed {
                    assert!(m.error.is_some(), "job {j}: a failure says why");
                }
                match &sut.finished[j] {
                    Some(snap) => assert_eq!(snap, &(full.clone(), events.clone()), "job {j} changed after it finished"),
                    None => sut.finished[j] = Some((full.clone(), events.clone())),
                }
            } else {
                assert_eq!(dones, 0, "job {j}: done before the end");
                assert!(full.result_json.is_none(), "job {j}: a result before the end");
            }
            assert!(events.windows(2).all(|w| w[1].id == w[0].id + 1), "job {j}: event ids increase by one");
        }
    }

    fn end(&self, run: usize, how: How, next: Option<(bool, u32)>, owner: usize) -> (Ended, Option<Claimed>) {
        let json = Some(format!("{{\"run\":{run}}}"));
        let (outcome, stop) = match how {
            How::Solved => (Ok((Status::Converged, json)), None),
            How::Crashed => (Err("solver error: boom".to_string()), None),
            How::UserStop => (Ok((Status::Cancelled, json)), Some(StopReason::UserCancel)),
            How::Shutdown => (Ok((Status::Cancelled, None)), Some(StopReason::Shutdown)),
            How::LateShutdown => (Ok((Status::TimeLimit, json)), Some(StopReason::Shutdown)),
        };
        let end = RunEnd { outcome, stop, progress: vec![progress(99)], ttl: HOUR };
        match next {
            None => (self.rt.block_on(self.store().finish(self.claims[run], end)).unwrap(), None),
            Some((short, max_attempts)) => {
                let lease = if short { SHORT_LEASE } else { HOUR };
                let next = NextClaim::new(&owner_name(owner), lease, max_attempts, HOUR);
                self.rt.block_on(self.store().finish_and_claim(self.claims[run], end, next)).unwrap()
            }
        }
    }

    /// A claim the model made (a new run in `after`) or did not.
    fn check_claim(&mut self, before: &Model, after: &Model, got: Option<Claimed>) {
        if after.runs.len() > before.runs.len() {
            let run = after.runs.last().unwrap();
            let c = got.expect("the model claimed a job");
            assert_eq!(c.claim.job, self.ids[run.job], "claim order");
            assert_eq!(c.attempt, after.jobs[run.job].attempts);
            assert_eq!(c.cancel_requested, after.jobs[run.job].cancel);
            assert!(!self.claims.iter().any(|k| k.claim == c.claim.claim), "a claim id is never reused");
            self.claims.push(c.claim);
        } else {
            assert!(got.is_none(), "nothing to claim, got {:?}", got.map(|c| c.claim));
        }
    }
}

fn progress(i: usize) -> Progress {
    Progress { iteration: i, objective_bps_hz: i as f64, elapsed_ms: i as f64 }
}

fn owner_name(owner: usize) -> String {
    format!("replica-{owner}")
}

struct Machine<B>(std::marker::PhantomData<B>);

impl<B: Backend> StateMachineTest for Machine<B> {
    type SystemUnderTest = Sut;
    type Reference = Lifecycle;

    fn init_test(_: &Model) -> Sut {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let (store, dir) = B::open(&rt);
        Sut { rt, store: Some(store), _dir: dir, ids: vec![], claims: vec![], finished: vec![], before: Model::default() }
    }

    fn apply(mut sut: Sut, after: &Model, step: Step) -> Sut {
        let before = std::mem::replace(&mut sut.before, after.clone());
        match step {
            Step::Submit => {
                let id = Uuid::new_v4();
                let job = NewJob {
                    id,
                    scenario_json: "{}".into(),
                    priority: Priority::Normal,
                    request_id: None,
                    client: Some("c".into()),
                    idempotency: None,
                    sweep: None,
                    deadline_in: None,
                    tenant: isac_uav::service::repo::DEFAULT_TENANT.to_string(),
                };
                match sut.rt.block_on(sut.store().insert(job, OPEN)).unwrap() {
                    Inserted::New(m) => assert_eq!(m.id, id),
                    other => panic!("submit: {other:?}"),
                }
                sut.ids.push(id);
                sut.finished.push(None);
            }
            Step::Claim { owner, short, max_attempts } => {
                let lease = if short { SHORT_LEASE } else { HOUR };
                let got = sut.rt.block_on(sut.store().claim(&owner_name(owner), lease, max_attempts, HOUR)).unwrap();
                sut.check_claim(&before, after, got);
            }
            Step::Heartbeat { run } | Step::Progress { run, .. } | Step::Finish { run, .. } if !before.runs[run].live => {
                // A dead claim: refused, and nothing changes.
                let job = before.runs[run].job;
                let was = sut.snapshot(job);
                let claim = sut.claims[run];
                match step {
                    Step::Heartbeat { .. } => {
                        assert_eq!(sut.rt.block_on(sut.store().heartbeat(claim, HOUR)).unwrap(), Owned::Lost)
                    }
                    Step::Progress { n, .. } => {
                        let p = (0..n).map(progress).collect();
                        assert_eq!(sut.rt.block_on(sut.store().progress(claim, p)).unwrap(), Owned::Lost)
                    }
                    Step::Finish { how, next, .. } => {
                        let (ended, got) = sut.end(run, how, next, before.runs[run].owner);
                        assert_eq!(ended, Ended::Lost);
                        // The claim that comes with it may take this very job (requeued by a
                        // reap), or fail it for its crashed starts: the model says which.
                        sut.check_claim(&before, after, got);
                        if before.jobs[job] != after.jobs[job] {
                            sut.check(after);
                            return sut;
                        }
                    }
                    _ => unreachable!(),
                }
                assert_eq!(sut.snapshot(job), was, "a dead claim wrote to job {job}");
            }
            Step::Heartbeat { run } => {
                let lease = if before.runs[run].short { SHORT_LEASE } else { HOUR };
                let cancel = before.jobs[before.runs[run].job].cancel;
                let owned = sut.rt.block_on(sut.store().heartbeat(sut.claims[run], lease)).unwrap();
                assert_eq!(owned, Owned::Yes { cancel_requested: cancel });
            }
            Step::Progress { run, n } => {
                let job = before.runs[run].job;
                let before_events = sut.snapshot(job).1.len();
                let p: Vec<Progress> = (0..n).map(progress).collect();
                let owned = sut.rt.block_on(sut.store().progress(sut.claims[run], p)).unwrap();
                assert_eq!(owned, Owned::Yes { cancel_requested: before.jobs[job].cancel });
                let (full, events) = sut.snapshot(job);
                assert_eq!(events.len(), before_events + n, "one event per iteration");
                assert_eq!(full.meta.progress, Some(progress(n - 1)), "the latest on the row");
            }
            Step::Finish { run, how, next } => {
                let job = before.runs[run].job;
                let (ended, got) = sut.end(run, how, next, before.runs[run].owner);
                // Released: the job went back to the queue (it may have been claimed again at once
                // only by a claim that came with another run's end, never with its own).
                let want = match (how, before.jobs[job].cancel) {
                    (How::Shutdown, false) => Ended::Released,
                    _ => Ended::Final(after.jobs[job].state),
                };
                assert_eq!(ended, want, "{how:?} of job {job}");
                sut.check_claim(&before, after, got);
            }
            Step::Cancel { job } => {
                let out = sut.rt.block_on(sut.store().request_cancel(sut.ids[job], HOUR)).unwrap().expect("the job exists");
                match (before.jobs[job].state, out) {
                    (JobState::Queued, CancelOutcome::Cancelled(m)) => assert_eq!(m.state, JobState::Cancelled),
                    (JobState::Running, CancelOutcome::Requested(m)) => assert!(m.cancel_requested),
                    (s, CancelOutcome::Finished(m)) if s.is_terminal() => assert_eq!(m.state, s),
                    (s, out) => panic!("cancel of a {s:?} job answered {out:?}"),
                }
            }
            Step::Reap { max_attempts } => {
                std::thread::sleep(EXPIRY_WAIT);
                let reaped = sut.rt.block_on(sut.store().reap(max_attempts, HOUR, false)).unwrap();
                let mut requeued = vec![];
                let mut failed = vec![];
                for (run, r) in before.runs.iter().enumerate() {
                    if r.live && !after.runs[run].live {
                        match after.jobs[r.job].state {
                            JobState::Queued => requeued.push(sut.ids[r.job]),
                            _ => failed.push(sut.ids[r.job]),
                        }
                    }
                }
                let sorted = |mut v: Vec<Uuid>| {
                    v.sort();
                    v
                };
                assert_eq!(sorted(reaped.requeued), sorted(requeued), "requeued");
                assert_eq!(sorted(reaped.failed), sorted(failed), "failed");
            }
        }
        sut.check(after);
        sut
    }

    fn teardown(mut sut: Sut, model: Model) {
        // Every acknowledged job runs to its end: the live runs finish, the queue drains.
        for (run, r) in model.runs.iter().enumerate() {
            if r.live {
                assert!(matches!(sut.end(run, How::Solved, None, r.owner).0, Ended::Final(_)));
            }
        }
        while let Some(c) = sut.rt.block_on(sut.store().claim("drain", HOUR, 100, HOUR)).unwrap() {
            sut.claims.push(c.claim);
            let run = sut.claims.len() - 1;
            assert!(matches!(sut.end(run, How::Solved, None, 0).0, Ended::Final(_)));
        }
        for j in 0..sut.ids.len() {
            let (full, events) = sut.snapshot(j);
            assert!(full.meta.state.is_terminal(), "job {j} did not end: {:?}", full.meta.state);
            assert_eq!(events.iter().filter(|e| e.kind == EventKind::Done).count(), 1, "job {j}: exactly one end");
        }
        drop(sut.store.take());
    }
}

/// Run `cases` random sequences of up to 30 steps on backend `B`.
fn run<B: Backend>(cases: u32) {
    let config = crate::helpers::seeded::proptest_config(cases);
    let mut runner = TestRunner::new(config.clone());
    let t = std::time::Instant::now();
    let result = runner.run(&Lifecycle::sequential_strategy(1..30), |(initial, steps, seen)| {
        Machine::<B>::test_sequential(config.clone(), initial, steps, seen);
        Ok(())
    });
    eprintln!("{}: {cases} cases in {:?}", B::NAME, t.elapsed());
    if let Err(e) = result {
        panic!("{}: {e}", B::NAME);
    }
}

#[test]
fn lifecycle_model_sqlite_memory() {
    run::<Memory>(64);
}

#[test]
fn lifecycle_model_sqlite_file() {
    run::<File>(16);
}

#[test]
fn lifecycle_model_postgres() {
    *CLUSTER.lock().unwrap() = Some(Arc::new(PgCluster::start()));
    let outcome = std::panic::catch_unwind(|| run::<Postgres>(16));
    // Stop the cluster whatever happened.
    drop(CLUSTER.lock().unwrap_or_else(|e| e.into_inner()).take());
    if let Err(panic) = outcome {
        std::panic::resume_unwind(panic);
    }
}
