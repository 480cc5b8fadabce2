//! The token every request carries on a non-loopback bind: read once from
//! `[http] token_file`, compared in constant time (no I/O in the check).

use std::path::Path;

/// The shortest token accepted: shorter ones are guessable.
pub const MIN_TOKEN_LEN: usize = 16;

/// A secret that requests must present.
#[derive(Clone)]
pub struct Token(Vec<u8>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(..)")
    }
}

impl Token {
    /// The token from a file's text, trimmed of surrounding white space.
    pub fn parse(text: &str) -> Result<Token, String> {
        let token = text.trim();
        if token.len() < MIN_TOKEN_LEN {
            return Err(format!(
                "holds {} characters; write a token of at least {MIN_TOKEN_LEN} (e.g. `openssl rand -hex 32`)",
                token.len()
            ));
        }
        if token.chars().any(|c| c.is_whitespace() || c.is_control()) {
            return Err("the token must be one word without spaces".to_string());
        }
        Ok(Token(token.as_bytes().to_vec()))
    }

    /// Reads `path`; the error is one line naming the file.
    pub fn read(path: &Path) -> Result<Token, String> {
        let fail = |m: String| format!("http.token_file {}: {m}", path.display());
        let text = std::fs::read_to_string(path)
            .map_err(|e| fail(format!("cannot read it: {e}; check [http] token_file")))?;
        Token::parse(&text).map_err(fail)
    }

    /// Whether the request's `Authorization` header (`Bearer TOKEN`) or its
    /// query's `token=` parameter holds the token.
    pub fn admits(&self, authorization: Option<&[u8]>, query: Option<&str>) -> bool {
        let bearer = authorization.and_then(|h| h.strip_prefix(b"Bearer "));
        let from_query = query.and_then(|q| {
            q.split('&')
                .find_map(|pair| pair.strip_prefix("token="))
                .map(str::as_bytes)
        });
        // Both are checked, so the time does not tell which was present.
        let by_header = bearer.is_some_and(|b| constant_time_eq(b, &self.0));
        let by_query = from_query.is_some_and(|q| constant_time_eq(q, &self.0));
        by_header | by_query
    }
}

/// `a == b` in a time that depends on the lengths only, not on where the
/// first difference is.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(diff) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const SECRET: &str = "0123456789abcdef0123";

    #[test]
    fn admits_the_token_by_header_or_query_and_nothing_else() {
        let t = Token::parse(&format!(" {SECRET}\n")).unwrap();
        let header = format!("Bearer {SECRET}");
        assert!(t.admits(Some(header.as_bytes()), None));
        assert!(t.admits(None, Some(&format!("kind=raw&token={SECRET}"))));
        assert!(!t.admits(None, None));
        assert!(!t.admits(Some(SECRET.as_bytes()), None), "no Bearer prefix");
        assert!(!t.admits(Some(b"Bearer 0123456789abcdef012"), None));
        assert!(!t.admits(None, Some(&format!("xtoken={SECRET}"))));
        assert!(!t.admits(None, Some(&format!("token={SECRET}x"))));
    }

    #[test]
    fn refuses_short_or_spaced_tokens() {
        assert!(Token::parse("short").unwrap_err().contains("at least 16"));
        assert!(Token::parse("0123456789 abcdef0123").is_err());
        assert!(Token::parse("").is_err());
    }

    proptest! {
        #[test]
        fn constant_time_eq_is_equality(a in proptest::collection::vec(any::<u8>(), 0..40),
                                        b in proptest::collection::vec(any::<u8>(), 0..40)) {
            prop_assert_eq!(constant_time_eq(&a, &b), a == b);
            prop_assert!(constant_time_eq(&a, &a));
        }
    }
}
