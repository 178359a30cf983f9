//! The shared token: every RPC carries `authorization: Bearer <token>`. The token comes from a file or
//! from the `GRIDLIGHT_TOKEN` environment variable and is never printed.

use std::path::Path;
use std::sync::Arc;

use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

pub const TOKEN_ENV: &str = "GRIDLIGHT_TOKEN";

#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    #[error("cannot read the token file {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("the token from {0} is empty")]
    Empty(String),
    #[error("the token from {0} contains characters not allowed in a header (use printable ASCII)")]
    Unprintable(String),
    #[error("no token: pass --token-file FILE or set {TOKEN_ENV}")]
    Missing,
    #[error("no randomness for a token: {0}")]
    NoRandomness(String),
}

/// A token, kept out of `Debug` output.
#[derive(Clone)]
pub struct Token(Arc<str>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(…)")
    }
}

impl Token {
    /// Validates a token string (surrounding whitespace is trimmed).
    pub fn new(raw: &str, from: &str) -> Result<Token, TokenError> {
        let t = raw.trim();
        if t.is_empty() {
            return Err(TokenError::Empty(from.into()));
        }
        if !t.bytes().all(|b| (0x21..0x7f).contains(&b)) {
            return Err(TokenError::Unprintable(from.into()));
        }
        Ok(Token(t.into()))
    }

    /// A fresh 192-bit token (hex) for a master and the workers it starts itself.
    pub fn random() -> Result<Token, TokenError> {
        let mut b = [0u8; 24];
        getrandom::fill(&mut b).map_err(|e| TokenError::NoRandomness(e.to_string()))?;
        let hex: String = b.iter().map(|x| format!("{x:02x}")).collect();
        Ok(Token(hex.into()))
    }

    /// From `file` if given, else from `GRIDLIGHT_TOKEN`.
    pub fn load(file: Option<&Path>) -> Result<Token, TokenError> {
        match file {
            Some(p) => {
                let s = std::fs::read_to_string(p).map_err(|source| TokenError::Read {
                    path: p.display().to_string(),
                    source,
                })?;
                Token::new(&s, &p.display().to_string())
            }
            None => match std::env::var(TOKEN_ENV) {
                Ok(s) => Token::new(&s, TOKEN_ENV),
                Err(_) => Err(TokenError::Missing),
            },
        }
    }

    pub fn secret(&self) -> &str {
        &self.0
    }

    /// Adds the token to a request (client side).
    pub fn attach<T>(&self, mut req: Request<T>) -> Request<T> {
        let v: MetadataValue<_> = format!("Bearer {}", self.0)
            .parse()
            .expect("validated printable ASCII");
        req.metadata_mut().insert("authorization", v);
        req
    }

    /// A client interceptor that attaches the token to every call.
    pub fn client_interceptor(&self) -> Attach {
        Attach(self.clone())
    }

    /// A server interceptor refusing calls without this token with `UNAUTHENTICATED`.
    pub fn server_interceptor(
        &self,
    ) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone + Send + Sync + use<> {
        let t = self.clone();
        move |req: Request<()>| {
            let given = req
                .metadata()
                .get("authorization")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.strip_prefix("Bearer "));
            match given {
                Some(g) if constant_time_eq(g.as_bytes(), t.0.as_bytes()) => Ok(req),
                Some(_) => Err(Status::unauthenticated("wrong token")),
                None => Err(Status::unauthenticated("missing bearer token")),
            }
        }
    }
}

/// Attaches the token to every call of a client.
#[derive(Clone, Debug)]
pub struct Attach(Token);

impl tonic::service::Interceptor for Attach {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        Ok(self.0.attach(req))
    }
}

/// Compares without an early exit, so response timing does not reveal a common prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_tokens_are_long_printable_and_distinct() {
        let (a, b) = (Token::random().unwrap(), Token::random().unwrap());
        assert_eq!(a.secret().len(), 48);
        assert!(a.secret().bytes().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a.secret(), b.secret());
        // It passes the same checks as a token from a file.
        assert!(Token::new(a.secret(), "test").is_ok());
    }

    #[test]
    fn interceptor_checks_the_token() {
        let t = Token::new(" s3cret\n", "test").unwrap();
        let mut check = t.server_interceptor();
        assert!(check(t.attach(Request::new(()))).is_ok());
        let e = check(Request::new(())).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        let other = Token::new("s3creT", "test").unwrap();
        let e = check(other.attach(Request::new(()))).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(!format!("{t:?}").contains("s3cret"));
        assert!(matches!(Token::new("  ", "x"), Err(TokenError::Empty(_))));
        assert!(matches!(
            Token::new("a\u{7}b", "x"),
            Err(TokenError::Unprintable(_))
        ));
    }
}
