//! Thread priorities. The threads that answer RPCs (tokio's) keep the default priority; the
//! planning pool runs a little below them, so a refusal or a status answer is not stuck behind
//! a plan on a saturated machine; trainers run below planning, so one session's training does
//! not slow another session's plans. Linux `nice` values per thread (Linux gives each thread
//! its own nice value; elsewhere this is a no-op). The configured values are increments over
//! the nice value the server started at, as `nice -n` is: a server started under `nice -n 10`
//! keeps its order (RPC threads 10, planning 15, training 19) instead of asking for values
//! above its own, which an unprivileged process may not take. Lowering needs no privilege.

use std::sync::atomic::{AtomicI32, Ordering};

static BASE_NICE: AtomicI32 = AtomicI32::new(0);
static TRAINER_NICE: AtomicI32 = AtomicI32::new(0);

/// Records the calling thread's nice value as the one the increments are added to; called
/// once by the server before it starts any thread of its own.
pub fn record_base_nice() {
    if let Some(n) = current_thread_nice() {
        BASE_NICE.store(n, Ordering::Relaxed);
    }
}

/// The increment trainer threads started from now on add to the base nice value.
pub fn set_trainer_nice(increment: i32) {
    TRAINER_NICE.store(increment, Ordering::Relaxed);
}

/// Called first thing on a new trainer thread.
pub fn enter_trainer_thread() {
    set_current_thread_nice(TRAINER_NICE.load(Ordering::Relaxed));
}

/// Sets the calling thread's nice value to the base plus `increment` (at most 19, the
/// lowest priority); failures are logged, never fatal.
pub fn set_current_thread_nice(increment: i32) {
    if increment == 0 {
        return;
    }
    let nice = (BASE_NICE.load(Ordering::Relaxed) + increment).min(19);
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain syscalls on the calling thread's own id.
        let rc = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, nice)
        };
        if rc != 0 {
            tracing::warn!(nice, error = %std::io::Error::last_os_error(), "could not set the thread's nice value");
        }
    }
}

/// The calling thread's nice value (for tests and diagnostics).
pub fn current_thread_nice() -> Option<i32> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: as above; errno is cleared first because -1 is also a valid nice value.
        unsafe {
            *libc::__errno_location() = 0;
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            let v = libc::getpriority(libc::PRIO_PROCESS, tid);
            if *libc::__errno_location() == 0 {
                return Some(v);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_thread_lowers_only_itself_by_the_increment() {
        super::record_base_nice();
        let before = super::current_thread_nice();
        let inside = std::thread::spawn(|| {
            super::set_current_thread_nice(7);
            super::current_thread_nice()
        })
        .join()
        .unwrap();
        if cfg!(target_os = "linux") {
            let base = before.expect("a thread's nice value on Linux");
            assert_eq!(inside, Some((base + 7).min(19)));
        }
        assert_eq!(super::current_thread_nice(), before);
    }
}
