//! The Prometheus `/metrics` HTTP endpoint (plain HTTP/1.1 through hyper, on its own address,
//! loopback unless configured otherwise). Each scrape refreshes the per-session gauges from
//! the registry, then encodes [`crate::metrics`].

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::TcpListener;

use crate::metrics::{metrics, SessionLabels};
use crate::session::Registry;

/// Binds `at` and serves `/metrics` in a background task; returns the bound address.
pub async fn serve(at: SocketAddr, registry: Arc<Registry>) -> anyhow::Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = TcpListener::bind(at).await.map_err(|e| anyhow::anyhow!("metrics_listen {at}: {e}"))?;
    let bound = listener.local_addr()?;
    let task = tokio::spawn(async move {
        loop {
            let Ok((stream, _)) = listener.accept().await else { continue };
            let registry = registry.clone();
            tokio::spawn(async move {
                let service = hyper::service::service_fn(move |req| {
                    let registry = registry.clone();
                    async move { Ok::<_, Infallible>(answer(&req, &registry)) }
                });
                let _ = hyper::server::conn::http1::Builder::new().serve_connection(TokioIo::new(stream), service).await;
            });
        }
    });
    Ok((bound, task))
}

fn answer(req: &Request<Incoming>, registry: &Registry) -> Response<Full<Bytes>> {
    if req.uri().path() != "/metrics" {
        return plain(StatusCode::NOT_FOUND, "only /metrics is served here\n".into());
    }
    if req.method() != Method::GET && req.method() != Method::HEAD {
        return plain(StatusCode::METHOD_NOT_ALLOWED, "GET /metrics\n".into());
    }
    let m = metrics();
    let text = {
        let _one_scrape_at_a_time = m.scrape.lock();
        refresh_sessions(registry);
        m.encode()
    };
    let mut r = plain(StatusCode::OK, text);
    r.headers_mut().insert(hyper::header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8".parse().expect("static header"));
    r
}

fn plain(code: StatusCode, body: String) -> Response<Full<Bytes>> {
    let mut r = Response::new(Full::new(Bytes::from(body)));
    *r.status_mut() = code;
    r
}

/// Replaces the per-session gauges with the registry's sessions now (deleted ones vanish).
fn refresh_sessions(registry: &Registry) {
    let m = metrics();
    m.session_model_version.clear();
    m.session_updates_done.clear();
    m.session_updates_due.clear();
    m.session_transitions_stored.clear();
    let sessions = registry.list();
    m.sessions.set(sessions.len() as i64);
    for s in sessions {
        let st = s.status();
        let labels = SessionLabels { session: s.id.clone(), name: s.spec.name.clone() };
        m.session_model_version.get_or_create(&labels).set(st.model_version as i64);
        m.session_updates_done.get_or_create(&labels).set(st.updates_done as i64);
        m.session_updates_due.get_or_create(&labels).set(st.updates_due as i64);
        m.session_transitions_stored.get_or_create(&labels).set(st.transitions_stored as i64);
    }
}
