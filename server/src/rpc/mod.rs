//! The gRPC layer: the `gpmpc.v1.Planner` service. It validates, finds the session, admits
//! the plan past the overload bounds (`admission`), and hands the work to the learning core;
//! plans run on the compute pool, never on tokio's workers. `auth` is the bearer-token check
//! in front of it.

pub mod admission;
pub mod auth;
pub mod convert;
pub mod deadline;
pub mod validate;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gpmpc_proto::v1 as pb;
use gpmpc_proto::v1::planner_server::Planner;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::config::Limits;
use crate::config::Mode;
use crate::metrics::metrics;
use crate::plan::PlanError;
use crate::session::{PlanLimits, Registry, RegistryError, Session};
use admission::Admission;
use deadline::CallDeadline;

pub struct PlannerService {
    registry: Arc<Registry>,
    pool: Arc<rayon::ThreadPool>,
    limits: Limits,
    admission: Admission,
}

impl PlannerService {
    pub fn new(registry: Arc<Registry>, pool: Arc<rayon::ThreadPool>, limits: Limits) -> Self {
        let admission = Admission::new(limits.max_queued_plans, limits.max_plans_per_session);
        Self { registry, pool, limits, admission }
    }

    fn session(&self, id: &str) -> Result<Arc<Session>, Status> {
        validate::session_id(id)?;
        self.registry.get(id).ok_or_else(|| Status::not_found(format!("session_id: no session {id:?}")))
    }
}

/// Counts an answered RPC by method and code.
fn counted<T>(method: &str, r: Result<Response<T>, Status>) -> Result<Response<T>, Status> {
    metrics().count_rpc(method, r.as_ref().map_or_else(|s| s.code(), |_| tonic::Code::Ok));
    r
}

/// Decrements a gauge when dropped (a lockstep wait that ends in any way).
struct GaugeGuard(&'static prometheus_client::metrics::gauge::Gauge);

impl Drop for GaugeGuard {
    fn drop(&mut self) {
        self.0.dec();
    }
}

/// Raised when the call it belongs to is dropped (the caller cancelled, or its deadline
/// passed and the answer left), so the plan working for it stops at its next step.
struct AbandonOnDrop(Arc<AtomicBool>);

impl Drop for AbandonOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Observations one PlanBatch may carry.
const MAX_BATCH: usize = 1024;

/// The largest model file ImportModel reads.
const MAX_MODEL_FILE: usize = 512 << 20;

/// Bytes per message of an exported model file (well under the 1 MiB message limit).
const MODEL_CHUNK: usize = 256 << 10;

/// How long before the deadline a best-effort plan stops: the time its answer needs to be
/// handed back, encoded and sent.
const BEST_EFFORT_MARGIN: Duration = Duration::from_micros(500);

fn deadline_exceeded(what: &str) -> Status {
    Status::deadline_exceeded(format!("{what} could not finish before the request deadline"))
}

/// The status of a planning job's answer (see `spawn_planning`).
fn planning_outcome<T>(outcome: Result<Result<T, PlanError>, tokio::sync::oneshot::error::RecvError>, what: &str) -> Result<T, Status> {
    match outcome {
        Ok(Ok(t)) => Ok(t),
        Ok(Err(PlanError::DeadlineExceeded | PlanError::Abandoned | PlanError::OutOfTime)) => Err(deadline_exceeded(what)),
        Ok(Err(PlanError::Panicked(why))) => Err(Status::internal(format!("the planner failed: {why}"))),
        Err(_) => Err(Status::internal("the planner dropped the request")),
    }
}

#[tonic::async_trait]
impl Planner for PlannerService {
    async fn create_session(&self, request: Request<pb::CreateSessionRequest>) -> Result<Response<pb::CreateSessionResponse>, Status> {
        counted("CreateSession", self.create_session_inner(request.into_inner()).await)
    }

    async fn plan(&self, request: Request<pb::PlanRequest>) -> Result<Response<pb::PlanResponse>, Status> {
        let received = Instant::now();
        let r = counted("Plan", self.plan_inner(request, received).await);
        match &r {
            Ok(_) => metrics().plan_duration.observe(received.elapsed().as_secs_f64()),
            Err(s) if s.code() == tonic::Code::ResourceExhausted => metrics().plan_refusal.observe(received.elapsed().as_secs_f64()),
            Err(_) => {}
        }
        r
    }

    async fn stream_transitions(&self, request: Request<Streaming<pb::Transition>>) -> Result<Response<pb::StreamTransitionsResponse>, Status> {
        counted("StreamTransitions", self.stream_transitions_inner(request).await)
    }

    async fn get_status(&self, request: Request<pb::GetStatusRequest>) -> Result<Response<pb::SessionStatus>, Status> {
        counted("GetStatus", self.get_status_inner(request))
    }

    async fn list_sessions(&self, _request: Request<pb::ListSessionsRequest>) -> Result<Response<pb::ListSessionsResponse>, Status> {
        counted("ListSessions", self.list_sessions_inner())
    }

    async fn delete_session(&self, request: Request<pb::DeleteSessionRequest>) -> Result<Response<pb::DeleteSessionResponse>, Status> {
        counted("DeleteSession", self.delete_session_inner(request.into_inner()).await)
    }

    async fn update_session(&self, request: Request<pb::UpdateSessionRequest>) -> Result<Response<pb::UpdateSessionResponse>, Status> {
        counted("UpdateSession", self.update_session_inner(request.into_inner()).await)
    }

    async fn plan_batch(&self, request: Request<pb::PlanBatchRequest>) -> Result<Response<pb::PlanBatchResponse>, Status> {
        counted("PlanBatch", self.plan_batch_inner(request).await)
    }

    type ExportModelStream = tokio_stream::Iter<std::vec::IntoIter<Result<pb::ExportModelChunk, Status>>>;

    async fn export_model(&self, request: Request<pb::ExportModelRequest>) -> Result<Response<Self::ExportModelStream>, Status> {
        counted("ExportModel", self.export_model_inner(request.into_inner()).await)
    }

    async fn import_model(&self, request: Request<Streaming<pb::ImportModelChunk>>) -> Result<Response<pb::CreateSessionResponse>, Status> {
        counted("ImportModel", self.import_model_inner(request.into_inner()).await)
    }
}

impl PlannerService {
    async fn create_session_inner(&self, r: pb::CreateSessionRequest) -> Result<Response<pb::CreateSessionResponse>, Status> {
        let spec = validate::create_request(r, &self.limits)?;
        let (obs_dim, act_dim) = (spec.obs_dim, spec.act_dim);
        let registry = self.registry.clone();
        let created = tokio::task::spawn_blocking(move || registry.create(spec)).await.map_err(|e| Status::internal(format!("session start panicked: {e}")))?;
        match created {
            Ok((session, created)) => {
                if created {
                    tracing::info!(session = %session.id, name = %session.spec.name, obs_dim, act_dim, "session created");
                }
                Ok(Response::new(pb::CreateSessionResponse { session_id: session.id.clone(), created, config: Some(session.config().to_effective()) }))
            }
            Err(e) => Err(registry_status(e, "exists with a different spec")),
        }
    }

    async fn plan_inner(&self, request: Request<pb::PlanRequest>, received: Instant) -> Result<Response<pb::PlanResponse>, Status> {
        let deadline = request.extensions().get::<CallDeadline>().map(|d| d.0);
        let r = request.into_inner();
        validate::session_id(&r.session_id)?;
        let (session, session_permit) = self.admission.enter_session(&self.registry, &r.session_id)?;
        validate::finite_vector("observation", &r.observation, session.spec.obs_dim)?;

        if session.config().mode != Mode::Lockstep && r.wait_for_transitions.is_some() {
            return Err(Status::failed_precondition("wait_for_transitions: only lockstep sessions wait for transitions"));
        }
        // Checked before each stage: a call whose deadline has passed (its body arrived late,
        // its lockstep wait ended just in time) starts no work that nobody would wait for.
        let expired = || deadline.is_some_and(|d| Instant::now() >= d);
        if expired() {
            return Err(deadline_exceeded("the plan"));
        }
        let best_effort = match pb::OnDeadline::try_from(r.on_deadline) {
            Ok(pb::OnDeadline::Error) => false,
            Ok(pb::OnDeadline::BestEffort) => true,
            Err(_) => return Err(Status::invalid_argument(format!("on_deadline: unknown value {}", r.on_deadline))),
        };
        // A best-effort plan stops early enough for its answer to leave before the deadline.
        let best_effort_by = deadline.filter(|_| best_effort).map(|d| d.checked_sub(BEST_EFFORT_MARGIN).unwrap_or(received));
        if session.config().mode == Mode::Lockstep {
            let waited_for = deadline.unwrap_or(received + self.limits.lockstep_wait_limit);
            // A best-effort plan ends its wait in time to plan with the model there is.
            let wait_until = best_effort_by.unwrap_or(waited_for);
            let want = r.wait_for_transitions.unwrap_or(0);
            metrics().lockstep_waiters.inc();
            let _waiting = GaugeGuard(&metrics().lockstep_waiters);
            tokio::select! {
                waited = session.wait_for_lockstep(want) => if waited.is_err() {
                    return Err(Status::not_found(format!("session_id: session {:?} was deleted while this plan waited for it", r.session_id)));
                },
                _ = tokio::time::sleep_until(wait_until.into()), if best_effort_by.is_none() => return Err(deadline_exceeded("waiting for the lockstep trainer")),
                _ = tokio::time::sleep_until(wait_until.into()), if best_effort_by.is_some() => {}
            }
        }

        if expired() {
            return Err(deadline_exceeded("the plan"));
        }
        // A best-effort plan with no time for one MPPI iteration is answered here with the
        // policy's action, without waiting for a planning thread.
        if let (Some(by), Some(t)) = (best_effort_by, session.iteration_estimate()) {
            if Instant::now() + t > by {
                let p = session.policy_action(&r.observation);
                metrics().plans_cut_short.inc();
                session.count_cut_short();
                return Ok(Response::new(plan_response(p)));
            }
        }
        let pool_permit = self.admission.enter_pool()?;
        let obs = r.observation.clone();
        let (episode_start, explore) = (r.episode_start, r.explore);
        let abandoned = Arc::new(AtomicBool::new(false));
        let _abandon_on_drop = AbandonOnDrop(abandoned.clone());
        let rx = self.spawn_planning(pool_permit, session.clone(), "a plan", move |s| {
            s.plan(&obs, episode_start, explore, PlanLimits { deadline, best_effort_by, abandoned: Some(&abandoned) })
        });
        let _session_place = session_permit;
        let outcome = match (best_effort_by, deadline) {
            // A best-effort plan the pool has not answered in time (it is busy, or this
            // thread's turn came late) gets the policy's action here; the job stops unread.
            (Some(by), _) => match tokio::time::timeout_at((by + BEST_EFFORT_MARGIN / 2).into(), rx).await {
                Ok(r) => r,
                Err(_) => Ok(Ok(session.policy_action(&r.observation))),
            },
            (None, Some(d)) => match tokio::time::timeout_at(d.into(), rx).await {
                Ok(r) => r,
                Err(_) => return Err(deadline_exceeded("the plan")),
            },
            (None, None) => rx.await,
        };
        let p = planning_outcome(outcome, "the plan")?;
        if p.cut_short {
            metrics().plans_cut_short.inc();
            session.count_cut_short();
        }
        Ok(Response::new(plan_response(p)))
    }

    /// Runs `job` on the planning pool for one call and returns where its result arrives. The
    /// pool's place leaves with the job: a plan whose caller gave up still holds it until the
    /// pool has dropped the job, so the bound is the pool's true queue (the session's place
    /// stays with the call). A job whose caller went away while it waited never starts, and a
    /// panic is caught at the pool's edge: the caller gets INTERNAL and every other session
    /// keeps its planner.
    fn spawn_planning<T: Send + 'static>(
        &self,
        pool_permit: admission::PoolPermit,
        session: Arc<Session>,
        what: &'static str,
        job: impl FnOnce(&Session) -> Result<T, PlanError> + Send + 'static,
    ) -> tokio::sync::oneshot::Receiver<Result<T, PlanError>> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let admitted = Instant::now();
        self.pool.spawn(move || {
            let permits = pool_permit;
            metrics().plan_queue_wait.observe(admitted.elapsed().as_secs_f64());
            if tx.is_closed() {
                return; // the caller went away (deadline or cancel) while this waited
            }
            metrics().plans_running.inc();
            let running = GaugeGuard(&metrics().plans_running);
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(&session))).unwrap_or_else(|p| {
                metrics().panics_caught.inc();
                let why = crate::panic_message(&*p);
                tracing::error!(session = %session.id, panic = %why, "{what} panicked");
                Err(PlanError::Panicked(why))
            });
            if matches!(result, Err(PlanError::Abandoned)) {
                metrics().plans_abandoned.inc();
            }
            // Released before the answer leaves, so the caller's next plan finds its place free.
            drop((running, permits));
            let _ = tx.send(result);
        });
        rx
    }

    async fn stream_transitions_inner(&self, request: Request<Streaming<pb::Transition>>) -> Result<Response<pb::StreamTransitionsResponse>, Status> {
        let mut stream = request.into_inner();
        // Sessions this stream stored into: made durable before the acknowledgement.
        let mut touched: Vec<Arc<Session>> = Vec::new();
        let (mut accepted, mut rejected) = (0u64, 0u64);
        let mut first_rejection = String::new();
        let mut reject = |why: String, rejected: &mut u64| {
            *rejected += 1;
            metrics().transitions_rejected.inc();
            if first_rejection.is_empty() {
                first_rejection = why;
            }
        };
        let idle = self.limits.stream_idle_timeout;
        // Why the stream ended before its end: the answer is then that error, after what came
        // before it was made durable (a frame that cannot be decoded ends a gRPC stream, so
        // nothing after it can be read, and an OK answer would hide that).
        let mut ended_early: Option<Status> = None;
        loop {
            let item = match tokio::time::timeout(idle, stream.next()).await {
                Ok(Some(item)) => item,
                Ok(None) => break,
                Err(_) => {
                    ended_early = Some(Status::deadline_exceeded(format!(
                        "stream: no transition for {:?} (limits.stream_idle_timeout); the {accepted} transitions before were stored",
                        idle
                    )));
                    break;
                }
            };
            let t = match item {
                Ok(t) => t,
                Err(status) => {
                    metrics().transitions_rejected.inc();
                    ended_early = Some(Status::new(
                        status.code(),
                        format!(
                            "stream: transition {} could not be read ({}); the {accepted} transitions before it were stored and nothing after it was read",
                            accepted + rejected,
                            status.message()
                        ),
                    ));
                    break;
                }
            };
            let session = match self.session(&t.session_id) {
                Ok(s) => s,
                Err(status) => {
                    reject(status.message().to_string(), &mut rejected);
                    continue;
                }
            };
            match validate::transition(&session.spec, &t) {
                Ok(stored) => match session.store(std::iter::once(stored)) {
                    Ok(_) => {
                        accepted += 1;
                        metrics().transitions_accepted.inc();
                        if !touched.iter().any(|s| Arc::ptr_eq(s, &session)) {
                            touched.push(session);
                        }
                    }
                    Err(e) => reject(format!("transition {} (episode {}, step {}): storage: {e}", accepted + rejected, t.episode, t.step), &mut rejected),
                },
                Err(why) => reject(format!("transition {} (episode {}, step {}): {why}", accepted + rejected, t.episode, t.step), &mut rejected),
            }
        }
        if !touched.is_empty() {
            let synced = tokio::task::spawn_blocking(move || touched.iter().try_for_each(|s| s.sync().map_err(|e| format!("session {}: {e}", s.id))))
                .await
                .map_err(|e| Status::internal(format!("storage: the sync panicked: {e}")))?;
            if let Err(why) = synced {
                tracing::error!(error = %why, "transitions could not be made durable");
                return Err(Status::internal(format!("storage: the stream's {accepted} transitions are not known to be durable: {why}")));
            }
        }
        if let Some(status) = ended_early {
            return Err(status);
        }
        Ok(Response::new(pb::StreamTransitionsResponse { accepted, rejected, first_rejection }))
    }

    fn get_status_inner(&self, request: Request<pb::GetStatusRequest>) -> Result<Response<pb::SessionStatus>, Status> {
        let session = self.session(&request.into_inner().session_id)?;
        let s = session.status();
        Ok(Response::new(pb::SessionStatus {
            session_id: session.id.clone(),
            name: session.spec.name.clone(),
            model_version: s.model_version,
            transitions_stored: s.transitions_stored,
            updates_done: s.updates_done,
            updates_due: s.updates_due,
            latest_losses: Some(pb::Losses { reward: s.losses.reward, value: s.losses.value, dynamics: s.losses.dynamics, policy: s.losses.policy }),
            plan_latency_p50_us: s.plan_p50_us,
            plan_latency_p99_us: s.plan_p99_us,
            plans_served: s.plans_served,
            plans_cut_short: s.plans_cut_short,
            mode: session.config().mode_proto() as i32,
            observation_dim: session.spec.obs_dim as u32,
            action_dim: session.spec.act_dim as u32,
            trainer_state: s.trainer_state,
            gp: s.gp.map(|g| pb::GpStatus {
                kernel: g.kernel,
                active: g.active,
                refits_done: g.refits_done,
                refits_failed: g.refits_failed,
                num_inducing_points: g.num_inducing,
                last_refit_seconds: g.last_refit_s,
                last_mll: g.last_mll,
                refit_transitions: g.refit_transitions,
                last_error: g.last_error,
                hyper_steps_failed: g.hyper_steps_failed,
                noise: g.noise,
                outputscale: g.outputscale,
                lengthscale_inputs: g.lengthscales.first().map_or(0, |l| l.len() as u32),
                lengthscales: g.lengthscales.concat(),
            }),
            checkpoint_model_version: s.checkpoint_version,
            held_out: s.held_out.map(|h| pb::HeldOutError {
                episodes: h.episodes,
                transitions: h.transitions,
                horizon: h.horizon as u32,
                model_version: h.model_version,
                mlp: Some(prediction_error_proto(&h.mlp)),
                corrected: h.corrected.as_ref().map(prediction_error_proto),
            }),
            checkpoint_updates: s.checkpoint_updates,
            durability: s.durability,
        }))
    }

    fn list_sessions_inner(&self) -> Result<Response<pb::ListSessionsResponse>, Status> {
        let sessions = self
            .registry
            .list()
            .iter()
            .map(|s| {
                let st = s.status();
                pb::SessionSummary {
                    session_id: s.id.clone(),
                    name: s.spec.name.clone(),
                    observation_dim: s.spec.obs_dim as u32,
                    action_dim: s.spec.act_dim as u32,
                    model_version: st.model_version,
                    transitions_stored: st.transitions_stored,
                }
            })
            .collect();
        Ok(Response::new(pb::ListSessionsResponse { sessions }))
    }

    async fn update_session_inner(&self, r: pb::UpdateSessionRequest) -> Result<Response<pb::UpdateSessionResponse>, Status> {
        validate::session_id(&r.session_id)?;
        let session = self.session(&r.session_id)?;
        let changes = r.config.unwrap_or_default();
        let cfg = session.config().with_runtime_changes(&changes).map_err(|e| Status::invalid_argument(format!("config.{e}")))?;
        if session.is_imported() && cfg.mode != Mode::Frozen {
            return Err(Status::failed_precondition("config.mode: an imported model carries no training state; it serves frozen"));
        }
        let registry = self.registry.clone();
        let id = r.session_id;
        let updated = tokio::task::spawn_blocking(move || registry.update(&id, cfg)).await.map_err(|e| Status::internal(format!("update panicked: {e}")))?;
        match updated {
            Ok(Some(session)) => {
                tracing::info!(session = %session.id, mode = ?session.config().mode, "session settings changed");
                Ok(Response::new(pb::UpdateSessionResponse { config: Some(session.config().to_effective()) }))
            }
            Ok(None) => Err(Status::not_found("session_id: no such session")),
            Err(e) => Err(registry_status(e, "exists")),
        }
    }

    async fn plan_batch_inner(&self, request: Request<pb::PlanBatchRequest>) -> Result<Response<pb::PlanBatchResponse>, Status> {
        let deadline = request.extensions().get::<CallDeadline>().map(|d| d.0);
        let received = Instant::now();
        let r = request.into_inner();
        validate::session_id(&r.session_id)?;
        let (session, session_permit) = self.admission.enter_session(&self.registry, &r.session_id)?;
        if r.observations.is_empty() || r.observations.len() > MAX_BATCH {
            return Err(validate::invalid("observations", format!("must hold 1..={MAX_BATCH} observations, got {}", r.observations.len())));
        }
        for (i, o) in r.observations.iter().enumerate() {
            validate::finite_vector(&format!("observations[{i}]"), &o.values, session.spec.obs_dim)?;
        }
        let (plan_flops, plan_bytes) = session.plan_cost();
        let (flops, bytes) = (plan_flops * r.observations.len() as f64, plan_bytes * r.observations.len() as f64);
        if bytes > self.limits.max_session_bytes as f64 {
            return Err(validate::invalid(
                "observations",
                format!(
                    "{} plans need {bytes:.3e} bytes of workspace, over limits.max_session_bytes = {}; send fewer at once",
                    r.observations.len(),
                    self.limits.max_session_bytes
                ),
            ));
        }
        if flops > self.limits.max_plan_flops {
            return Err(validate::invalid(
                "observations",
                format!(
                    "{} plans cost {flops:.3e} flops, over limits.max_plan_flops = {:.3e}; send fewer at once",
                    r.observations.len(),
                    self.limits.max_plan_flops
                ),
            ));
        }
        if session.config().mode == Mode::Lockstep {
            let wait_until = deadline.unwrap_or(received + self.limits.lockstep_wait_limit);
            tokio::select! {
                waited = session.wait_for_lockstep(0) => if waited.is_err() {
                    return Err(Status::not_found(format!("session_id: session {:?} was deleted while this plan waited for it", r.session_id)));
                },
                _ = tokio::time::sleep_until(wait_until.into()) => return Err(deadline_exceeded("waiting for the lockstep trainer")),
            }
        }
        let pool_permit = self.admission.enter_pool()?;
        let observations: Vec<Vec<f32>> = r.observations.into_iter().map(|o| o.values).collect();
        let explore = r.explore;
        let abandoned = Arc::new(AtomicBool::new(false));
        let _abandon_on_drop = AbandonOnDrop(abandoned.clone());
        let rx = self.spawn_planning(pool_permit, session.clone(), "a plan batch", move |s| {
            s.plan_batch(&observations, explore, PlanLimits { deadline, best_effort_by: None, abandoned: Some(&abandoned) })
        });
        let _session_place = session_permit;
        let outcome = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), rx).await.map_err(|_| deadline_exceeded("the plan batch"))?,
            None => rx.await,
        };
        let plans = planning_outcome(outcome, "the plan batch")?;
        Ok(Response::new(pb::PlanBatchResponse { plans: plans.into_iter().map(plan_response).collect() }))
    }

    async fn export_model_inner(&self, r: pb::ExportModelRequest) -> Result<Response<<Self as Planner>::ExportModelStream>, Status> {
        validate::session_id(&r.session_id)?;
        let session = self.session(&r.session_id)?;
        let bytes = tokio::task::spawn_blocking(move || session.export_model())
            .await
            .map_err(|e| Status::internal(format!("export panicked: {e}")))?
            .map_err(|e| Status::failed_precondition(format!("session_id: {e}")))?;
        // Half the message limit leaves room for the message's own bytes.
        let chunk = MODEL_CHUNK.min(self.limits.max_message_bytes / 2);
        let chunks: Vec<_> = bytes.chunks(chunk).map(|c| Ok(pb::ExportModelChunk { data: c.to_vec() })).collect();
        Ok(Response::new(tokio_stream::iter(chunks)))
    }

    async fn import_model_inner(&self, mut stream: Streaming<pb::ImportModelChunk>) -> Result<Response<pb::CreateSessionResponse>, Status> {
        // The file is bounded as it arrives: no larger than a session may be, nor than
        // MAX_MODEL_FILE (a 2,048-unit model is about 200 MiB).
        let max_bytes = usize::try_from(self.limits.max_session_bytes).unwrap_or(usize::MAX).min(MAX_MODEL_FILE);
        let (mut name, mut bytes) = (None, Vec::new());
        while let Some(chunk) = stream.next().await {
            let chunk = chunk?;
            name.get_or_insert(chunk.name);
            if bytes.len() + chunk.data.len() > max_bytes {
                return Err(Status::invalid_argument(format!(
                    "data: the model file exceeds {max_bytes} bytes (limits.max_session_bytes, at most {MAX_MODEL_FILE})"
                )));
            }
            bytes.extend_from_slice(&chunk.data);
        }
        let name = name.unwrap_or_default();
        validate::session_name(&name)?;
        let registry = self.registry.clone();
        let limits = self.limits.clone();
        let imported = tokio::task::spawn_blocking(move || {
            let file = crate::session::model_file::decode(&bytes).map_err(|e| match e {
                crate::session::model_file::ModelFileError::Format(_) => Status::failed_precondition(format!("data: {e}")),
                crate::session::model_file::ModelFileError::Invalid(_) => Status::invalid_argument(format!("data: {e}")),
            })?;
            validate::spec_within_limits(&file.spec, &limits)?;
            registry.import(name, file, &bytes).map_err(|e| registry_status(e, "exists"))
        })
        .await
        .map_err(|e| Status::internal(format!("import panicked: {e}")))??;
        tracing::info!(session = %imported.id, name = %imported.spec.name, "model imported");
        Ok(Response::new(pb::CreateSessionResponse { session_id: imported.id.clone(), created: true, config: Some(imported.config().to_effective()) }))
    }

    async fn delete_session_inner(&self, r: pb::DeleteSessionRequest) -> Result<Response<pb::DeleteSessionResponse>, Status> {
        let id = r.session_id;
        validate::session_id(&id)?;
        let registry = self.registry.clone();
        let removed = tokio::task::spawn_blocking(move || registry.remove(&id).map(|s| s.id.clone()))
            .await
            .map_err(|e| Status::internal(format!("delete panicked: {e}")))?;
        match removed {
            Some(id) => {
                tracing::info!(session = %id, "session deleted");
                Ok(Response::new(pb::DeleteSessionResponse {}))
            }
            None => Err(Status::not_found("session_id: no such session")),
        }
    }
}

fn prediction_error_proto(e: &crate::world::model_error::PredictionError) -> pb::PredictionError {
    pb::PredictionError { state_mse_1: e.state_1, reward_mse_1: e.reward_1, state_mse_h: e.state_h, reward_mse_h: e.reward_h }
}

fn plan_response(p: crate::session::PlanResult) -> pb::PlanResponse {
    pb::PlanResponse {
        action: p.action,
        model_version: p.model_version,
        planning_time_us: p.planning_time.as_micros() as u64,
        value_estimate: p.value,
        random: p.random,
        action_sequence: p.sequence,
        predicted_states: p.predicted_states,
        predicted_rewards: p.predicted_rewards,
        iterations: p.iterations,
        cut_short: p.cut_short,
    }
}

/// The status a registry refusal answers; `taken` says how a name already in use is taken.
fn registry_status(e: RegistryError, taken: &str) -> Status {
    match e {
        RegistryError::AlreadyExists(name) => Status::already_exists(format!("name: a session named {name:?} {taken}")),
        RegistryError::Full(n) => Status::resource_exhausted(format!("sessions: the server holds its maximum of {n}")),
        RegistryError::BeingCreated(name) => Status::unavailable(format!("name: a session named {name:?} is being created; retry")),
        RegistryError::OverBudget(e) if e.total => Status::resource_exhausted(e.to_string()),
        RegistryError::OverBudget(e) => Status::invalid_argument(e.to_string()),
        RegistryError::ShuttingDown => Status::unavailable("the server is shutting down"),
        e @ RegistryError::Start(_) => Status::internal(e.to_string()),
    }
}
