//! Bearer-token authentication: a tonic interceptor in front of every service except health.
//! Tokens are compared in constant time and never logged or quoted in an answer.

use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

/// Accepts a request whose `authorization` header is `Bearer <token>` for a configured token;
/// accepts everything while no token is configured.
#[derive(Clone)]
pub struct BearerAuth {
    tokens: Arc<Vec<Vec<u8>>>,
}

impl BearerAuth {
    pub fn new(tokens: Vec<Vec<u8>>) -> Self {
        Self { tokens: Arc::new(tokens) }
    }

    pub fn enabled(&self) -> bool {
        !self.tokens.is_empty()
    }

    /// Whether `header` (the whole `authorization` value) carries an accepted token.
    pub fn accepts(&self, header: &[u8]) -> bool {
        let Some(presented) = strip_bearer(header) else { return false };
        // Every configured token is compared, so the time taken does not say which one (or
        // how much of one) matched; `ct_eq` on slices of unequal length is false at once,
        // which reveals only a token's length.
        let mut ok = subtle::Choice::from(0);
        for t in self.tokens.iter() {
            ok |= t.as_slice().ct_eq(presented);
        }
        ok.into()
    }

    pub fn check(&self, req: &Request<()>) -> Result<(), Status> {
        if !self.enabled() {
            return Ok(());
        }
        let header = req.metadata().get("authorization").map(|v| v.as_bytes());
        match header {
            Some(h) if self.accepts(h) => Ok(()),
            Some(_) => {
                crate::metrics::metrics().unauthenticated.inc();
                Err(Status::unauthenticated("authorization: the bearer token is not accepted"))
            }
            None => {
                crate::metrics::metrics().unauthenticated.inc();
                Err(Status::unauthenticated("authorization: missing; send `authorization: Bearer <token>`"))
            }
        }
    }
}

fn strip_bearer(header: &[u8]) -> Option<&[u8]> {
    // RFC 6750: the scheme is case-insensitive, one space before the token.
    let (scheme, token) = header.split_at_checked(7)?;
    scheme.eq_ignore_ascii_case(b"bearer ").then_some(token)
}

impl tonic::service::Interceptor for BearerAuth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        self.check(&req)?;
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(header: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(h) = header {
            r.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        r
    }

    #[test]
    fn only_a_configured_token_passes() {
        let auth = BearerAuth::new(vec![b"first-token-0123456789".to_vec(), b"second-token-0123456789".to_vec()]);
        assert!(auth.check(&req(Some("Bearer first-token-0123456789"))).is_ok());
        assert!(auth.check(&req(Some("bearer second-token-0123456789"))).is_ok());
        for bad in
            [None, Some("Bearer first-token-012345678"), Some("Bearer first-token-01234567890"), Some("Basic first-token-0123456789"), Some("Bearer"), Some("")]
        {
            let err = auth.check(&req(bad)).unwrap_err();
            assert_eq!(err.code(), tonic::Code::Unauthenticated, "{bad:?}");
            assert!(!err.message().contains("first-token"), "a token leaked into {:?}", err.message());
        }
    }

    #[test]
    fn no_tokens_means_open() {
        assert!(BearerAuth::new(vec![]).check(&req(None)).is_ok());
    }
}
