//! The caller's deadline, owned in one place: a tower layer in front of every service reads
//! `grpc-timeout` when a call's headers arrive and answers DEADLINE_EXCEEDED itself just before
//! the deadline, whatever the call is doing (its body still arriving, waiting for a lockstep
//! trainer, planning). tonic starts its own timer for the same header and answers CANCELLED when
//! it fires; this layer's timer ends [`DEADLINE_MARGIN`] earlier and sits inside tonic's, so it
//! is polled first and the caller reads DEADLINE_EXCEEDED, unless the machine delays the answer
//! by more than the margin and the caller's own timer fires first. The handlers read the same
//! instant from the request's extensions ([`CallDeadline`]) to stop their work in time.

use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tonic::codegen::BoxFuture;
use tonic::Status;
use tower::{Layer, Service};

/// How much earlier than the caller's deadline the server answers, so that its
/// DEADLINE_EXCEEDED arrives before the caller's own timer (and tonic's) fire: this, or a
/// quarter of a shorter timeout (a best-effort plan under a 2 ms deadline needs its time).
pub const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

/// When a call must be answered by, if its caller set a deadline.
#[derive(Debug, Clone, Copy)]
pub struct CallDeadline(pub Instant);

/// A `grpc-timeout` value as the gRPC spec writes it: 1 to 8 digits and a unit; anything else
/// means no deadline, as tonic reads it.
pub fn parse_timeout(header: &str) -> Option<Duration> {
    let (digits, unit) = header.split_at(header.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The instant to answer by for a call received at `received` with this header; `None`
/// without a (valid) header, or when it lies beyond what an `Instant` can hold.
pub fn deadline_of(header: Option<&str>, received: Instant) -> Option<Instant> {
    let timeout = parse_timeout(header?)?;
    received.checked_add(timeout.saturating_sub(DEADLINE_MARGIN.min(timeout / 4)))
}

#[derive(Debug, Clone, Copy, Default)]
pub struct DeadlineLayer;

impl<S> Layer<S> for DeadlineLayer {
    type Service = Deadline<S>;

    fn layer(&self, inner: S) -> Deadline<S> {
        Deadline { inner }
    }
}

#[derive(Debug, Clone)]
pub struct Deadline<S> {
    inner: S,
}

impl<S, B> Service<http::Request<B>> for Deadline<S>
where
    S: Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        let deadline = deadline_of(req.headers().get("grpc-timeout").and_then(|v| v.to_str().ok()), Instant::now());
        if let Some(d) = deadline {
            req.extensions_mut().insert(CallDeadline(d));
        }
        let call = self.inner.call(req);
        Box::pin(async move {
            let Some(d) = deadline else { return call.await };
            tokio::select! {
                biased;
                answered = call => answered,
                _ = tokio::time::sleep_until(d.into()) => {
                    crate::metrics::metrics().deadline_answers.inc();
                    Ok(Status::deadline_exceeded("the call could not finish before its deadline").into_http())
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timeouts_parse_as_the_spec_writes_them_and_never_overflow() {
        assert_eq!(parse_timeout("5m"), Some(Duration::from_millis(5)));
        assert_eq!(parse_timeout("99999999H"), Some(Duration::from_secs(99_999_999 * 3600)));
        for bad in ["18446744073709551615S", "123456789m", "5X", "S", "", "-5m", "+5m", "5 m"] {
            assert_eq!(parse_timeout(bad), None, "{bad:?}");
        }
        let now = Instant::now();
        assert!(deadline_of(Some("99999999H"), now).is_some_and(|d| d > now));
        assert_eq!(deadline_of(Some("10m"), now), Some(now + Duration::from_millis(8)), "answered 2 ms early");
        assert_eq!(deadline_of(Some("2m"), now), Some(now + Duration::from_micros(1500)), "a short deadline keeps three quarters of it");
        assert_eq!(deadline_of(Some("0n"), now), Some(now), "due at once");
    }
}
