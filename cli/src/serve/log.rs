//! The server's log on stderr: one line per request and one per connection that ends, as
//! `key=value` text or (`--log-format json`) one JSON object per line for log shippers. Anything a
//! client wrote (an error that quotes its dtype, a key) is escaped and truncated.

use clap::ValueEnum;
use serde_json::{json, Map, Value};
use std::time::{SystemTime, UNIX_EPOCH};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Text,
    Json,
}

#[derive(Clone, Copy)]
pub struct Log {
    pub format: Format,
}

impl Log {
    /// One event: `fields` in order, the text ones (a client's words among them) made safe.
    pub fn event(&self, event: &str, fields: &[(&str, Value)]) {
        eprintln!("{}", self.line(event, fields));
    }

    fn line(&self, event: &str, fields: &[(&str, Value)]) -> String {
        match self.format {
            Format::Json => {
                let mut m = Map::new();
                let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
                m.insert("time".into(), json!((now * 1e3).round() / 1e3));
                m.insert("event".into(), json!(event));
                for (k, v) in fields {
                    let v = match v {
                        Value::String(s) => Value::String(truncated(s)),
                        v => v.clone(),
                    };
                    m.insert((*k).into(), v);
                }
                Value::Object(m).to_string()
            }
            Format::Text => {
                let mut line = event.to_string();
                for (k, v) in fields {
                    let v = match v {
                        // Bare when it is one plain word, quoted (and escaped) otherwise.
                        Value::String(s) if !s.is_empty() && s.chars().all(|c| c.is_ascii_graphic() && c != '"') => {
                            truncated(s)
                        }
                        Value::String(s) => {
                            format!("\"{}\"", escaped(&truncated(s).replace('\\', "\\\\").replace('"', "\\\"")))
                        }
                        v => v.to_string(),
                    };
                    line.push_str(&format!(" {k}={v}"));
                }
                line
            }
        }
    }
}

/// The most characters of one field kept.
const KEEP: usize = 300;

fn truncated(text: &str) -> String {
    let more = text.chars().count().saturating_sub(KEEP);
    if more == 0 {
        return text.to_string();
    }
    let mut out: String = text.chars().take(KEEP).collect();
    out.push_str(&format!("… ({more} more characters)"));
    out
}

/// Text that may carry what a client sent, made safe for a text log line: control characters
/// escaped (no forged lines, no terminal escapes). Truncated (`truncated`) before, not after.
fn escaped(text: &str) -> String {
    let mut out = String::new();
    for c in text.chars() {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_text_is_escaped_and_truncated_for_the_log() {
        let line = escaped(&truncated("bad dtype `\u{1b}[31m<f4\nforged: ok`"));
        assert!(!line.contains('\u{1b}') && !line.contains('\n'), "{line}");
        assert!(line.contains("\\u{1b}[31m<f4\\nforged"), "{line}");
        let long = escaped(&truncated(&"x".repeat(1000)));
        assert!(long.starts_with(&"x".repeat(300)) && long.ends_with("(700 more characters)"), "{long}");
    }

    #[test]
    fn one_line_per_event_in_either_format() {
        let fields = [("conn", json!(3)), ("outcome", json!("invalid")), ("error", json!("`x`: bad\n\"forged\"=1"))];
        let text = Log { format: Format::Text }.line("request", &fields);
        assert_eq!(text, r#"request conn=3 outcome=invalid error="`x`: bad\n\"forged\"=1""#);
        let line = Log { format: Format::Json }.line("request", &fields);
        assert!(!line.contains('\n'), "{line}");
        let v: Value = serde_json::from_str(&line).unwrap();
        assert_eq!((v["event"].as_str(), v["conn"].as_u64()), (Some("request"), Some(3)));
        assert_eq!(v["error"].as_str(), Some("`x`: bad\n\"forged\"=1"), "JSON keeps the text, escaped by JSON");
    }
}
