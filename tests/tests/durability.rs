//! Durability: the real `gpmpc-server` with a data directory, killed with SIGKILL
//! in the middle of a transition stream, or stopped and given a torn log, then restarted on
//! the same directory.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{pendulum_spec, small_config, transition, ServerProcess, TempDir};
use gpmpc_client::proto::{self, SessionStatus};
use gpmpc_client::GpmpcClient;

/// A Pendulum-shaped transition: 58 bytes as a log record (8 of header, 50 of payload).
const RECORD_BYTES: u64 = 58;

struct Dirs {
    _tmp: TempDir,
    config: PathBuf,
    data: PathBuf,
}

fn dirs(label: &str, config: &str) -> Dirs {
    let tmp = TempDir::new(label);
    let config_path = tmp.join("server.toml");
    std::fs::write(&config_path, config).unwrap();
    let data = tmp.join("data");
    Dirs { config: config_path, data, _tmp: tmp }
}

fn start(d: &Dirs) -> ServerProcess {
    ServerProcess::start(&["--config", d.config.to_str().unwrap(), "--data-dir", d.data.to_str().unwrap()])
}

fn log_path(d: &Dirs, id: &str) -> PathBuf {
    d.data.join("sessions").join(id).join("transitions.log")
}

/// Polls status until `done` holds (the trainer works in the background).
async fn wait_for(c: &mut GpmpcClient, id: &str, what: &str, done: impl Fn(&SessionStatus) -> bool) -> SessionStatus {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let s = c.status(id).await.expect("status");
        if done(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}: {s:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn truncate_by(path: &Path, bytes: u64) {
    let f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
    let len = f.metadata().unwrap().len();
    f.set_len(len - bytes).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_mid_stream_loses_no_acknowledged_transition_and_restores_the_checkpoint() {
    let d = dirs("crash", "[durability]\ncheckpoint_every_updates = 10\n");
    let mut server = start(&d);
    let mut c = server.client().await;
    // 20 seed steps, then 20 updates at once and one per further transition.
    let id = c.create_session(pendulum_spec("crash", small_config(proto::Mode::Realtime, 20))).await.unwrap().session_id;

    let mut acked = 0;
    for episode in 0..3 {
        let ack = c.stream_transitions((0..25).map(|s| transition(&id, episode, s))).await.unwrap();
        assert_eq!((ack.accepted, ack.rejected), (25, 0));
        acked += ack.accepted;
    }
    let before = wait_for(&mut c, &id, "a checkpoint of a trained model", |s| s.updates_done >= s.updates_due && s.checkpoint_model_version >= 1).await;
    assert_eq!(before.transitions_stored, acked);

    // A stream that is never acknowledged: the trainer is still busy with it when the
    // server is killed.
    let stream = c.open_transition_stream();
    let in_flight = 40;
    for s in 0..in_flight {
        stream.send(transition(&id, 3, s)).await.unwrap();
    }
    let sent_at = Instant::now();
    wait_for(&mut c, &id, "the in-flight stream to reach the replay", |s| s.transitions_stored > acked || sent_at.elapsed() > Duration::from_secs(2)).await;
    server.child.kill().expect("SIGKILL");
    let killed = server.child.wait().expect("wait");
    assert!(!killed.success(), "the server was killed, not stopped: {killed:?}");
    drop(stream);
    drop(server);

    let restarted = Instant::now();
    let server = start(&d);
    let mut c = server.client().await;
    let s = c.status(&id).await.expect("the session survives the crash");
    eprintln!("before the kill: {before:?}\nafter the restart: {s:?}");
    assert!(
        s.transitions_stored >= acked && s.transitions_stored <= acked + in_flight,
        "every acknowledged transition is back: {} stored, {acked} acknowledged, {in_flight} more sent unacknowledged",
        s.transitions_stored
    );
    assert!(s.checkpoint_model_version >= before.checkpoint_model_version, "{s:?} vs {before:?}");
    assert!(s.model_version >= before.checkpoint_model_version && s.updates_done >= before.checkpoint_updates, "{s:?} vs {before:?}");
    assert!(s.durability.contains(&format!("restored {} transitions", s.transitions_stored)), "{}", s.durability);
    assert!(s.durability.contains("checkpoint ckpt-"), "{}", s.durability);
    assert_eq!((s.name.as_str(), s.observation_dim, s.action_dim), ("crash", 3, 1), "the spec is restored");

    // Plans are served at once, by the restored model (past seeding: not random).
    let p = c.plan(&id, &[1.0, 0.0, 0.0], true, false).await.expect("the first plan after the restart");
    eprintln!("first plan answered {:?} after the restart was started", restarted.elapsed());
    assert!(!p.random && p.model_version >= before.checkpoint_model_version, "{p:?}");
    assert!((-2.0..=2.0).contains(&p.action[0]) && p.value_estimate.is_finite());

    // The restored session goes on: it learns from what is streamed next.
    let ack = c.stream_transitions((0..10).map(|k| transition(&id, 4, k))).await.unwrap();
    assert_eq!(ack.accepted, 10);
    let after = wait_for(&mut c, &id, "the trainer to catch up after the restart", |x| x.updates_done >= x.updates_due).await;
    assert_eq!(after.transitions_stored, s.transitions_stored + 10);
    // Recreating it by name finds the restored one (same id, spec, seed).
    let again = c.create_session(pendulum_spec("crash", small_config(proto::Mode::Realtime, 20))).await.unwrap();
    assert_eq!((again.session_id.as_str(), again.created), (id.as_str(), false));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_torn_or_corrupt_log_tail_is_truncated_reported_and_the_good_records_kept() {
    let d = dirs("torn", "");
    let mut server = start(&d);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("torn", small_config(proto::Mode::Realtime, 20))).await.unwrap().session_id;
    let other = c.create_session(pendulum_spec("other", small_config(proto::Mode::Realtime, 20))).await.unwrap().session_id;
    let ack = c.stream_transitions((0..30).map(|s| transition(&id, 0, s))).await.unwrap();
    assert_eq!(ack.accepted, 30);
    c.stream_transitions((0..3).map(|s| transition(&other, 0, s))).await.unwrap();
    let before = wait_for(&mut c, &id, "the trainer to catch up", |s| s.updates_done >= s.updates_due && s.model_version >= 1).await;
    // A clean stop checkpoints the model it last published.
    assert_eq!(server.terminate(Duration::from_secs(20)), Some(0));
    drop(server);
    let log = log_path(&d, &id);
    assert_eq!(std::fs::metadata(&log).unwrap().len(), 16 + 30 * RECORD_BYTES);

    // Torn: the last record loses its last 5 bytes, as if the machine died mid-write.
    truncate_by(&log, 5);
    let mut server = start(&d);
    let mut c = server.client().await;
    let s = c.status(&id).await.expect("the server starts despite the torn log");
    assert_eq!(s.transitions_stored, 29, "the 29 whole records are kept");
    assert!(
        s.durability.contains("torn tail of 53 bytes at offset 1698 truncated (record cut after 45 of 50 payload bytes); 29 good records kept"),
        "{}",
        s.durability
    );
    assert_eq!((s.model_version, s.updates_done), (before.model_version, before.updates_done), "the checkpoint of the stop is restored");
    assert_eq!(s.checkpoint_model_version, before.model_version);
    assert_eq!(std::fs::metadata(&log).unwrap().len(), 16 + 29 * RECORD_BYTES, "the tail is cut from the file");
    let p = c.plan(&id, &[1.0, 0.0, 0.0], true, false).await.expect("plans are served at once");
    assert_eq!((p.model_version, p.random), (before.model_version, false));
    let o = c.status(&other).await.unwrap();
    assert_eq!(o.transitions_stored, 3);
    assert!(!o.durability.contains("torn"), "the other session's log is intact: {}", o.durability);
    assert_eq!(server.terminate(Duration::from_secs(20)), Some(0));
    drop(server);

    // Corrupt: one flipped byte inside the last record's payload fails its checksum.
    let mut bytes = std::fs::read(&log).unwrap();
    let n = bytes.len();
    bytes[n - 20] ^= 0x08;
    std::fs::write(&log, &bytes).unwrap();
    let mut server = start(&d);
    let mut c = server.client().await;
    let s = c.status(&id).await.unwrap();
    assert_eq!(s.transitions_stored, 28);
    assert!(s.durability.contains("checksum mismatch") && s.durability.contains("28 good records kept"), "{}", s.durability);

    // The truncated log takes new records after the good ones.
    let ack = c.stream_transitions((28..33).map(|k| transition(&id, 0, k))).await.unwrap();
    assert_eq!(ack.accepted, 5);
    assert_eq!(server.terminate(Duration::from_secs(20)), Some(0));
    drop(server);
    let server = start(&d);
    let mut c = server.client().await;
    let s = c.status(&id).await.unwrap();
    assert_eq!(s.transitions_stored, 33);
    assert!(!s.durability.contains("torn"), "{}", s.durability);

    // A deleted session stays deleted.
    c.delete_session(&other).await.unwrap();
    drop(server);
    let server = start(&d);
    let mut c = server.client().await;
    let names: Vec<String> = c.list_sessions().await.unwrap().into_iter().map(|s| s.name).collect();
    assert_eq!(names, vec!["torn".to_string()]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_data_dir_nothing_is_kept() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("mem", small_config(proto::Mode::Realtime, 20))).await.unwrap().session_id;
    c.stream_transitions((0..5).map(|s| transition(&id, 0, s))).await.unwrap();
    let s = c.status(&id).await.unwrap();
    assert_eq!((s.checkpoint_model_version, s.durability.as_str()), (0, ""));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gp_session_killed_after_a_refit_comes_back_with_its_correction() {
    let d = dirs("gp-crash", "[durability]\ncheckpoint_every_updates = 1\n");
    let mut server = start(&d);
    let mut c = server.client().await;
    let mut cfg = small_config(proto::Mode::Lockstep, 20);
    cfg.gp = Some(proto::GpConfig { kernel: Some("rbf".into()), num_inducing_points: Some(24), mll_subsample: Some(32), ..Default::default() });
    let id = c.create_session(pendulum_spec("gp-crash", cfg)).await.unwrap().session_id;
    // Each episode is acknowledged before the plan that waits for it: only acknowledged
    // transitions are promised to survive a crash.
    let episode = |e: u64| {
        let id = &id;
        (0..20u64).map(move |step| proto::Transition { truncated: step == 19, ..transition(id, e, step) }).collect::<Vec<_>>()
    };
    for e in 0..2u64 {
        assert_eq!(c.stream_transitions(episode(e)).await.unwrap().accepted, 20);
        let req = proto::PlanRequest {
            session_id: id.clone(),
            observation: vec![1.0, 0.0, 0.0],
            explore: true,
            episode_start: true,
            wait_for_transitions: Some(20 * (e + 1)),
            ..Default::default()
        };
        c.plan_with(req, None).await.unwrap();
    }
    let before = c.status(&id).await.unwrap();
    let gp_before = before.gp.clone().unwrap();
    assert!(gp_before.active && gp_before.refits_done == 2 && gp_before.refit_transitions == 40, "{gp_before:?}");
    assert_eq!(before.checkpoint_model_version, before.model_version, "checkpointed right after the refit");

    server.child.kill().expect("SIGKILL");
    server.child.wait().expect("wait");
    drop(server);
    let server = start(&d);
    let mut c = server.client().await;
    let after = c.status(&id).await.expect("the session survives the crash");
    let gp_after = after.gp.clone().unwrap();
    assert!(after.durability.contains("GP correction rebuilt from 40 transitions"), "{}", after.durability);
    assert_eq!(after.model_version, before.model_version, "the corrected snapshot is served again under its version");
    assert!(gp_after.active && gp_after.last_error.is_empty(), "{gp_after:?}");
    assert_eq!(
        (gp_after.refits_done, gp_after.refits_failed, &gp_after.num_inducing_points, gp_after.refit_transitions),
        (gp_before.refits_done, gp_before.refits_failed, &gp_before.num_inducing_points, gp_before.refit_transitions)
    );
    let p = c.plan(&id, &[1.0, 0.0, 0.0], true, false).await.expect("plans at once");
    assert_eq!(p.model_version, before.model_version);

    // Training and refitting go on from there.
    assert_eq!(c.stream_transitions(episode(2)).await.unwrap().accepted, 20);
    let req = proto::PlanRequest {
        session_id: id.clone(),
        observation: vec![1.0, 0.0, 0.0],
        explore: true,
        episode_start: true,
        wait_for_transitions: Some(60),
        ..Default::default()
    };
    let p = c.plan_with(req, None).await.unwrap();
    let s = c.status(&id).await.unwrap();
    assert_eq!((s.gp.unwrap().refits_done, s.transitions_stored), (3, 60));
    assert!(p.model_version > before.model_version);
}
