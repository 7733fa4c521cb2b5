//! Admission control of plans. Two bounds stand in front of the planning pool:
//! - a per-session cap on plans in flight (lockstep waits included), so one session's flood
//!   holds at most that many slots and every other session still finds room;
//! - a global bound on plans admitted to the pool (queued or running), so the pool's queue
//!   never grows without bound: past it a plan is refused at once with RESOURCE_EXHAUSTED.
//!
//! Both are `try` acquisitions (never a wait), which is what makes the refusal fast. The pool
//! permit travels with the job and is released when the pool is done with it, so a plan whose
//! caller gave up (deadline, cancel) still counts until the pool has dropped it (a job nobody
//! waits for any more is skipped when its turn comes). The session permit belongs to the call:
//! a session's calls in flight, released when the call is answered or abandoned.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::Status;

use crate::metrics::metrics;
use crate::session::{Registry, Session};

pub struct Admission {
    pool_slots: Arc<Semaphore>,
    capacity: usize,
    per_session: usize,
}

/// A plan's place among its session's plans in flight.
pub struct SessionPermit {
    session: Arc<Session>,
}

impl Drop for SessionPermit {
    fn drop(&mut self) {
        self.session.plans_in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// A plan's place in the pool's bounded queue.
pub struct PoolPermit {
    _permit: OwnedSemaphorePermit,
}

impl Drop for PoolPermit {
    fn drop(&mut self) {
        metrics().plans_admitted.dec();
    }
}

impl Admission {
    pub fn new(capacity: usize, per_session: usize) -> Self {
        metrics().plan_queue_capacity.set(capacity as i64);
        Self { pool_slots: Arc::new(Semaphore::new(capacity)), capacity, per_session }
    }

    /// Finds the session and takes one of its in-flight slots.
    pub fn enter_session(&self, registry: &Registry, id: &str) -> Result<(Arc<Session>, SessionPermit), Status> {
        let session = registry.get(id).ok_or_else(|| Status::not_found(format!("session_id: no session {id:?}")))?;
        let before = session.plans_in_flight.fetch_add(1, Ordering::AcqRel);
        let permit = SessionPermit { session: session.clone() };
        if before >= self.per_session {
            return Err(Status::resource_exhausted(format!(
                "session_id: session {id:?} already has {} plans in flight (limits.max_plans_per_session); retry later",
                self.per_session
            )));
        }
        Ok((session, permit))
    }

    /// Takes a place in the pool's queue, or refuses at once when it is full.
    pub fn enter_pool(&self) -> Result<PoolPermit, Status> {
        match self.pool_slots.clone().try_acquire_owned() {
            Ok(p) => {
                metrics().plans_admitted.inc();
                Ok(PoolPermit { _permit: p })
            }
            Err(_) => Err(Status::resource_exhausted(format!(
                "plan: the planning pool is saturated ({} plans queued or running, limits.max_queued_plans); retry later",
                self.capacity
            ))),
        }
    }

    /// Plans queued or running now.
    pub fn admitted(&self) -> usize {
        self.capacity - self.pool_slots.available_permits()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pool_bound_refuses_past_capacity_and_frees_on_drop() {
        let a = Admission::new(2, 8);
        let p1 = a.enter_pool().unwrap();
        let _p2 = a.enter_pool().unwrap();
        let err = a.enter_pool().err().unwrap();
        assert_eq!(err.code(), tonic::Code::ResourceExhausted);
        assert!(err.message().contains("max_queued_plans"), "{}", err.message());
        assert_eq!(a.admitted(), 2);
        drop(p1);
        assert_eq!(a.admitted(), 1);
        assert!(a.enter_pool().is_ok());
    }
}
