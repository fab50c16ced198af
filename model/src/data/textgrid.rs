//! Praat TextGrid files (word alignments, BEAT2 `textgrid/`).
//!
//! Both text formats Praat writes are read: the long one (`xmin = 0`, `item [1]:`,
//! `intervals [1]:` ...) and the short one (bare values, one per line). They carry the same
//! sequence of values; the long one only adds labels. So the parser tokenises the file into
//! numbers, quoted strings (a doubled `""` is one `"`, and strings may span lines) and the
//! `<exists>` / `<absent>` flags, skips every other word, anything in `[...]` and `!` comments,
//! and reads the values in order:
//!
//! ```text
//! "ooTextFile" "TextGrid" xmin xmax <exists> n_tiers
//! per tier:  "IntervalTier" name xmin xmax n  then n x (xmin xmax text)
//!        or  "TextTier"     name xmin xmax n  then n x (time mark)
//! ```
//!
//! Encodings: UTF-8 (with or without BOM) and UTF-16 LE/BE (with BOM, or detected from the
//! zero bytes of ASCII text).

use std::path::Path;

use super::{DataError, Result};

/// A parsed TextGrid.
#[derive(Clone, Debug, PartialEq)]
pub struct TextGrid {
    /// Start time (s).
    pub xmin: f64,
    /// End time (s).
    pub xmax: f64,
    /// Tiers in file order (tier 0 holds the words in BEAT2).
    pub tiers: Vec<Tier>,
}

/// The kind of a tier.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TierKind {
    /// `IntervalTier`: labelled intervals.
    Interval,
    /// `TextTier` (point tier): labelled instants, stored as intervals with `xmin == xmax`.
    Point,
}

/// One tier.
#[derive(Clone, Debug, PartialEq)]
pub struct Tier {
    /// Tier name (e.g. `words`).
    pub name: String,
    /// Interval or point tier.
    pub kind: TierKind,
    /// Start time (s).
    pub xmin: f64,
    /// End time (s).
    pub xmax: f64,
    /// Intervals (or points) in file order.
    pub intervals: Vec<Interval>,
}

/// A labelled interval `[xmin, xmax]` (a point has `xmin == xmax`).
#[derive(Clone, Debug, PartialEq)]
pub struct Interval {
    /// Start (s).
    pub xmin: f64,
    /// End (s).
    pub xmax: f64,
    /// The mark, unescaped (`""` in the file is `"`); empty for silence.
    pub text: String,
}

/// A TextGrid that does not parse: the 1-based line and what is wrong.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {reason}")]
pub struct ParseError {
    /// 1-based line of the offending token (the last line at end of file).
    pub line: usize,
    /// What is wrong.
    pub reason: String,
}

impl TextGrid {
    /// Reads and parses a TextGrid file.
    ///
    /// # Errors
    /// [`DataError::Read`] if the file cannot be read, [`DataError::TextGrid`] if it does not
    /// parse.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| DataError::Read {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        Self::parse_bytes(&bytes).map_err(|e| DataError::TextGrid {
            path: path.to_path_buf(),
            line: e.line,
            reason: e.reason,
        })
    }

    /// Parses the raw bytes of a TextGrid file (UTF-8 or UTF-16, see the module docs).
    pub fn parse_bytes(bytes: &[u8]) -> std::result::Result<Self, ParseError> {
        Self::parse(&decode(bytes)?)
    }

    /// Parses TextGrid text (long or short format).
    pub fn parse(text: &str) -> std::result::Result<Self, ParseError> {
        let mut p = Parser {
            tokens: tokenize(text)?,
            pos: 0,
            last_line: text.lines().count().max(1),
        };
        let file_type = p.string("the file type")?;
        if !file_type.starts_with("ooTextFile") {
            return Err(p.error_prev(format!(
                "file type is \"{file_type}\", expected \"ooTextFile\""
            )));
        }
        let class = p.string("the object class")?;
        if class != "TextGrid" {
            return Err(p.error_prev(format!(
                "object class is \"{class}\", expected \"TextGrid\""
            )));
        }
        let (xmin, xmax) = (p.number("xmin")?, p.number("xmax")?);
        let n_tiers = match p.next() {
            Some(Token {
                value: Value::Flag(true),
                ..
            }) => p.count("the number of tiers")?,
            Some(Token {
                value: Value::Flag(false),
                ..
            }) => 0,
            _ => {
                return Err(
                    p.error_prev("expected <exists> or <absent> after the time range".into())
                );
            }
        };
        let mut tiers = Vec::with_capacity(n_tiers.min(64));
        for _ in 0..n_tiers {
            tiers.push(parse_tier(&mut p)?);
        }
        if let Some(t) = p.next() {
            return Err(ParseError {
                line: t.line,
                reason: "unexpected value after the last tier".into(),
            });
        }
        Ok(TextGrid { xmin, xmax, tiers })
    }
}

/// One tier: its class, name, time range and intervals (or points).
fn parse_tier(p: &mut Parser) -> std::result::Result<Tier, ParseError> {
    let class = p.string("a tier class")?;
    let kind = match class.as_str() {
        "IntervalTier" => TierKind::Interval,
        "TextTier" => TierKind::Point,
        other => return Err(p.error_prev(format!("unknown tier class \"{other}\""))),
    };
    let name = p.string("a tier name")?;
    let (t_min, t_max) = (p.number("tier xmin")?, p.number("tier xmax")?);
    let n = p.count("the number of intervals")?;
    let mut intervals = Vec::with_capacity(n.min(1 << 16));
    for _ in 0..n {
        let interval = match kind {
            TierKind::Interval => {
                let (a, b) = (p.number("interval xmin")?, p.number("interval xmax")?);
                if b < a {
                    return Err(p.error_prev(format!("interval ends ({b}) before it starts ({a})")));
                }
                Interval {
                    xmin: a,
                    xmax: b,
                    text: p.string("interval text")?,
                }
            }
            TierKind::Point => {
                let t = p.number("point time")?;
                Interval {
                    xmin: t,
                    xmax: t,
                    text: p.string("point mark")?,
                }
            }
        };
        intervals.push(interval);
    }
    Ok(Tier {
        name,
        kind,
        xmin: t_min,
        xmax: t_max,
        intervals,
    })
}

/// Decodes UTF-8 / UTF-16 (BOM or zero-byte detection) into a string without BOM.
fn decode(bytes: &[u8]) -> std::result::Result<String, ParseError> {
    let utf16 = |bytes: &[u8], little: bool| -> std::result::Result<String, ParseError> {
        let units = bytes.chunks_exact(2).map(|c| {
            if little {
                u16::from_le_bytes([c[0], c[1]])
            } else {
                u16::from_be_bytes([c[0], c[1]])
            }
        });
        char::decode_utf16(units)
            .collect::<std::result::Result<String, _>>()
            .map_err(|e| ParseError {
                line: 1,
                reason: format!("invalid UTF-16: {e}"),
            })
    };
    match bytes {
        [0xEF, 0xBB, 0xBF, rest @ ..] => utf8(rest),
        [0xFF, 0xFE, rest @ ..] => utf16(rest, true),
        [0xFE, 0xFF, rest @ ..] => utf16(rest, false),
        [a, 0, ..] if *a != 0 => utf16(bytes, true),
        [0, b, ..] if *b != 0 => utf16(bytes, false),
        _ => utf8(bytes),
    }
}

fn utf8(bytes: &[u8]) -> std::result::Result<String, ParseError> {
    std::str::from_utf8(bytes).map(str::to_owned).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        ParseError {
            line,
            reason: format!("invalid UTF-8: {e}"),
        }
    })
}

#[derive(Debug)]
enum Value {
    Number(f64),
    Str(String),
    Flag(bool),
}

#[derive(Debug)]
struct Token {
    value: Value,
    line: usize,
}

/// The rest of a quoted string (its opening `"` consumed; `""` is a quote), counting lines.
fn quoted(
    chars: &mut std::iter::Peekable<std::str::Chars>,
    line: &mut usize,
) -> std::result::Result<Token, ParseError> {
    let start = *line;
    let mut s = String::new();
    loop {
        match chars.next() {
            Some('"') if chars.peek() == Some(&'"') => {
                chars.next();
                s.push('"');
            }
            Some('"') => break,
            Some(ch) => {
                if ch == '\n' {
                    *line += 1;
                }
                s.push(ch);
            }
            None => {
                return Err(ParseError {
                    line: start,
                    reason: "unterminated string".into(),
                });
            }
        }
    }
    Ok(Token {
        value: Value::Str(s),
        line: start,
    })
}

/// Splits the text into values, skipping labels, `[...]` groups and `!` comments.
fn tokenize(text: &str) -> std::result::Result<Vec<Token>, ParseError> {
    let mut tokens = Vec::new();
    let mut chars = text.chars().peekable();
    let mut line = 1;
    while let Some(&c) = chars.peek() {
        match c {
            '\n' => {
                line += 1;
                chars.next();
            }
            c if c.is_whitespace() => {
                chars.next();
            }
            '"' => {
                chars.next();
                tokens.push(quoted(&mut chars, &mut line)?);
            }
            '[' => {
                // Array indices such as `item [1]:` or `intervals [12]:`.
                for ch in chars.by_ref() {
                    if ch == '\n' {
                        line += 1;
                    }
                    if ch == ']' {
                        break;
                    }
                }
            }
            '!' => {
                // A comment runs to the end of the line.
                while chars.peek().is_some_and(|&ch| ch != '\n') {
                    chars.next();
                }
            }
            _ => {
                let mut word = String::new();
                while let Some(&ch) = chars.peek() {
                    if ch.is_whitespace() || ch == '"' || ch == '[' || ch == '!' {
                        break;
                    }
                    word.push(ch);
                    chars.next();
                }
                let value = match word.as_str() {
                    "<exists>" => Some(Value::Flag(true)),
                    "<absent>" => Some(Value::Flag(false)),
                    w => w
                        .parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .map(Value::Number),
                };
                if let Some(value) = value {
                    tokens.push(Token { value, line });
                }
            }
        }
    }
    Ok(tokens)
}

struct Parser {
    tokens: Vec<Token>,
    pos: usize,
    last_line: usize,
}

impl Parser {
    fn next(&mut self) -> Option<&Token> {
        let t = self.tokens.get(self.pos);
        self.pos += 1;
        t
    }

    fn error_prev(&self, reason: String) -> ParseError {
        let line = self
            .tokens
            .get(self.pos.saturating_sub(1))
            .map_or(self.last_line, |t| t.line);
        ParseError { line, reason }
    }

    fn unexpected(&self, what: &str) -> ParseError {
        let found = match self.tokens.get(self.pos.saturating_sub(1)) {
            Some(Token {
                value: Value::Number(v),
                ..
            }) => format!("the number {v}"),
            Some(Token {
                value: Value::Str(s),
                ..
            }) => format!("the string \"{s}\""),
            Some(Token {
                value: Value::Flag(_),
                ..
            }) => "a flag".to_owned(),
            None => {
                return ParseError {
                    line: self.last_line,
                    reason: format!("unexpected end of file, expected {what}"),
                };
            }
        };
        self.error_prev(format!("expected {what}, found {found}"))
    }

    fn number(&mut self, what: &str) -> std::result::Result<f64, ParseError> {
        match self.next() {
            Some(Token {
                value: Value::Number(v),
                ..
            }) => Ok(*v),
            _ => Err(self.unexpected(what)),
        }
    }

    fn count(&mut self, what: &str) -> std::result::Result<usize, ParseError> {
        let v = self.number(what)?;
        if v < 0.0 || v.fract() != 0.0 {
            return Err(
                self.error_prev(format!("{what} must be a non-negative integer, found {v}"))
            );
        }
        Ok(v as usize)
    }

    fn string(&mut self, what: &str) -> std::result::Result<String, ParseError> {
        match self.next() {
            Some(Token {
                value: Value::Str(s),
                ..
            }) => Ok(s.clone()),
            _ => Err(self.unexpected(what)),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const LONG: &str = r#"File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0 
xmax = 2.5 
tiers? <exists> 
size = 2 
item []: 
    item [1]:
        class = "IntervalTier" 
        name = "words" 
        xmin = 0 
        xmax = 2.5 
        intervals: size = 3 
        intervals [1]:
            xmin = 0 
            xmax = 0.8 
            text = "" 
        intervals [2]:
            xmin = 0.8 
            xmax = 1.6 
            text = "say ""hi""" 
        intervals [3]:
            xmin = 1.6 
            xmax = 2.5 
            text = "end" 
    item [2]:
        class = "TextTier" 
        name = "beats" 
        xmin = 0 
        xmax = 2.5 
        points: size = 1 
        points [1]:
            number = 1.25 
            mark = "b" 
"#;

    const SHORT: &str = r#"File type = "ooTextFile"
Object class = "TextGrid"

0
2.5
<exists>
2
"IntervalTier"
"words"
0
2.5
3
0
0.8
""
0.8
1.6
"say ""hi"""
1.6
2.5
"end"
"TextTier"
"beats"
0
2.5
1
1.25
"b"
"#;

    fn check(tg: &TextGrid) {
        assert_eq!((tg.xmin, tg.xmax), (0.0, 2.5));
        assert_eq!(tg.tiers.len(), 2);
        let words = &tg.tiers[0];
        assert_eq!(
            (words.name.as_str(), words.kind),
            ("words", TierKind::Interval)
        );
        let texts: Vec<&str> = words.intervals.iter().map(|i| i.text.as_str()).collect();
        assert_eq!(texts, ["", "say \"hi\"", "end"]);
        assert_eq!(
            (words.intervals[1].xmin, words.intervals[1].xmax),
            (0.8, 1.6)
        );
        assert_eq!(tg.tiers[1].kind, TierKind::Point);
        assert_eq!(
            tg.tiers[1].intervals,
            vec![Interval {
                xmin: 1.25,
                xmax: 1.25,
                text: "b".into()
            }]
        );
    }

    #[test]
    fn long_and_short_formats_agree() {
        let long = TextGrid::parse(LONG).unwrap();
        check(&long);
        assert_eq!(TextGrid::parse(SHORT).unwrap(), long);
    }

    #[test]
    fn utf16_and_bom() {
        let mut le = vec![0xFF, 0xFE];
        le.extend(LONG.encode_utf16().flat_map(u16::to_le_bytes));
        check(&TextGrid::parse_bytes(&le).unwrap());
        let mut be = vec![0xFE, 0xFF];
        be.extend(SHORT.encode_utf16().flat_map(u16::to_be_bytes));
        check(&TextGrid::parse_bytes(&be).unwrap());
        let no_bom: Vec<u8> = SHORT.encode_utf16().flat_map(u16::to_le_bytes).collect();
        check(&TextGrid::parse_bytes(&no_bom).unwrap());
        let mut utf8 = vec![0xEF, 0xBB, 0xBF];
        utf8.extend_from_slice(LONG.as_bytes());
        check(&TextGrid::parse_bytes(&utf8).unwrap());
    }

    #[test]
    fn non_ascii_marks_survive() {
        let text = SHORT.replace("\"end\"", "\"caf\u{e9} \u{4f60}\u{597d}\"");
        let mut le = vec![0xFF, 0xFE];
        le.extend(text.encode_utf16().flat_map(u16::to_le_bytes));
        let tg = TextGrid::parse_bytes(&le).unwrap();
        assert_eq!(tg.tiers[0].intervals[2].text, "caf\u{e9} \u{4f60}\u{597d}");
    }

    #[test]
    fn truncated_file_names_the_missing_value() {
        let cut = &LONG[..LONG.find("intervals [3]").unwrap()];
        let err = TextGrid::parse(cut).unwrap_err();
        assert!(
            err.reason
                .contains("unexpected end of file, expected interval xmin"),
            "{err}"
        );
    }

    #[test]
    fn wrong_header_and_bad_values() {
        let err = TextGrid::parse("File type = \"ooBinaryFile\"\nObject class = \"TextGrid\"\n")
            .unwrap_err();
        assert_eq!(err.line, 1);
        let err = TextGrid::parse(&LONG.replace("xmax = 1.6", "xmax = 0.5")).unwrap_err();
        assert!(err.reason.contains("ends"), "{err}");
        let err = TextGrid::parse(&LONG.replace("text = \"end\"", "text = 3")).unwrap_err();
        assert!(
            err.reason
                .contains("expected interval text, found the number 3"),
            "{err}"
        );
        let err = TextGrid::parse(&LONG.replace("\"say \"\"hi\"\"\"", "\"open")).unwrap_err();
        assert!(
            err.reason.contains("expected") || err.reason.contains("unterminated"),
            "{err}"
        );
    }
}
