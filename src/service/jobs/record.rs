//! The job document of the API (`GET /v1/jobs/{id}`, list items), built from the store's rows.

use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;
use time::OffsetDateTime;
use utoipa::ToSchema;
use uuid::Uuid;

use crate::model::Scenario;
use crate::solver::SolveResult;

use super::super::repo::{JobFull, JobMeta, JobState, Progress, StoreError};

/// The job document of `GET /v1/jobs/{id}`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct JobRecord {
    /// Job id (UUID v4).
    #[schema(value_type = String, format = "uuid")]
    pub id: Uuid,
    pub state: JobState,
    /// When the job was accepted (RFC 3339).
    #[serde(with = "time::serde::rfc3339")]
    #[schema(value_type = String, format = DateTime)]
    pub created_at: OffsetDateTime,
    /// When a worker last started it (RFC 3339); null while never started.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime, required = true)]
    pub started_at: Option<OffsetDateTime>,
    /// When it reached a terminal state (RFC 3339); null before.
    #[serde(with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime, required = true)]
    pub finished_at: Option<OffsetDateTime>,
    /// Latest solver iteration; null before the first one.
    #[schema(required = true)]
    pub progress: Option<Progress>,
    /// Starts of this job that count: 1 once it has started; one more each time the replica
    /// running it died (or froze, or lost the store) and it ran again from scratch. A graceful
    /// hand-back at shutdown does not count. After `--max-attempts` such starts it fails.
    #[serde(default)]
    #[schema(example = 1, required = true)]
    pub attempts: u32,
    /// When a finished job is deleted by retention (`finished_at` + `--result-ttl`, default
    /// 7 days; the oldest finished jobs may go earlier when more than `--max-stored-jobs`
    /// exist). Null while unfinished.
    #[serde(default, with = "time::serde::rfc3339::option")]
    #[schema(value_type = Option<String>, format = DateTime, required = true)]
    pub expires_at: Option<OffsetDateTime>,
    /// A cancel was requested (`DELETE`) and the job has not stopped yet.
    #[serde(default)]
    #[schema(required = true)]
    pub cancel_requested: bool,
    /// The sweep this job is a point of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>, format = "uuid")]
    pub sweep_id: Option<Uuid>,
    /// Its index in the sweep's plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_index: Option<u32>,
    /// The expanded scenario as the server runs it (after server limits, e.g. the clamped
    /// `solver.time_limit_s`); omitted in list items.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Scenario>)]
    pub scenario: Option<Box<RawValue>>,
    /// Why the job failed: present in state `failed` only, omitted otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The solver's result once it exists (omitted in list items). A cancelled job keeps its
    /// best-so-far result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<SolveResult>)]
    pub result: Option<Box<RawValue>>,
}

impl JobRecord {
    /// A list item: no scenario, no result.
    pub fn from_meta(m: &JobMeta) -> JobRecord {
        JobRecord {
            id: m.id,
            state: m.state,
            created_at: m.created_at,
            started_at: m.started_at,
            finished_at: m.finished_at,
            progress: m.progress,
            attempts: m.attempts,
            expires_at: m.expires_at,
            cancel_requested: m.cancel_requested && !m.state.is_terminal(),
            sweep_id: m.sweep.map(|(s, _)| s),
            sweep_index: m.sweep.map(|(_, i)| i),
            scenario: None,
            error: m.error.clone(),
            result: None,
        }
    }

    /// The full document. Stored JSON that does not parse is an integrity error.
    pub fn from_full(j: &JobFull) -> Result<JobRecord, StoreError> {
        let raw = |text: &str, what: &str| {
            RawValue::from_string(text.to_string())
                .map_err(|e| StoreError::Corrupt { store: "job", detail: format!("stored {what} of job {}: {e}", j.meta.id) })
        };
        let mut rec = JobRecord::from_meta(&j.meta);
        rec.scenario = Some(raw(&j.scenario_json, "scenario")?);
        rec.result = match &j.result_json {
            Some(r) => Some(raw(r, "result")?),
            None => None,
        };
        Ok(rec)
    }
}
