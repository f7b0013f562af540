//! Python's `json.dump` writes bare `NaN`, `Infinity` and `-Infinity`, which JSON (and serde_json)
//! rejects with a bare syntax error. Scene files written by Python tools can contain them, so the
//! parsers first turn each such token outside a string into a marked string; the typed parse then
//! reports "non-finite value" for the exact field instead of an opaque syntax error.

/// Prefix of a marked token inside the rewritten JSON string value.
pub const MARK: &str = "\u{1}non-finite:";

/// The text with every bare non-finite token outside strings replaced by `"<MARK><token>"`;
/// `None` when there is none (the common case: parse the original text).
pub fn mark_tokens(text: &str) -> Option<String> {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len() + 32);
    let (mut i, mut last, mut in_str, mut esc, mut any) = (0usize, 0usize, false, false, false);
    while i < b.len() {
        let c = b[i];
        if in_str {
            if esc {
                esc = false;
            } else if c == b'\\' {
                esc = true;
            } else if c == b'"' {
                in_str = false;
            }
            i += 1;
            continue;
        }
        if c == b'"' {
            in_str = true;
            i += 1;
            continue;
        }
        let tok = ["-Infinity", "Infinity", "NaN"].into_iter().find(|t| b[i..].starts_with(t.as_bytes()));
        if let Some(t) = tok {
            out.push_str(&text[last..i]);
            out.push('"');
            out.push_str(&MARK.replace('\u{1}', "\\u0001"));
            out.push_str(t);
            out.push('"');
            i += t.len();
            last = i;
            any = true;
            continue;
        }
        i += 1;
    }
    if !any {
        return None;
    }
    out.push_str(&text[last..]);
    Some(out)
}

/// The original token (`NaN`, `Infinity`, `-Infinity`) if `s` is a marked string.
pub fn marked(s: &str) -> Option<&str> {
    s.strip_prefix(MARK)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn marks_only_tokens_outside_strings() {
        let t = r#"{"a": NaN, "b": [1, -Infinity], "c": "NaN \" Infinity"}"#;
        let m = mark_tokens(t).unwrap();
        let v: serde_json::Value = serde_json::from_str(&m).unwrap();
        assert_eq!(marked(v["a"].as_str().unwrap()), Some("NaN"));
        assert_eq!(marked(v["b"][1].as_str().unwrap()), Some("-Infinity"));
        assert_eq!(v["c"].as_str().unwrap(), "NaN \" Infinity");
        assert!(mark_tokens(r#"{"a": 1.5}"#).is_none());
    }
}
