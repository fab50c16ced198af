//! Word timings (`words` messages) and their normalisation.
//!
//! Clients usually get word timings from a TTS engine, each in its own shape. A
//! `words` message carries exactly one of these shapes, and decoding normalises all
//! of them to [`Word`]s with times in seconds on the session's audio clock (0 = first
//! received sample):
//!
//! | key               | shape                                                        | times        |
//! |-------------------|--------------------------------------------------------------|--------------|
//! | `words`           | `[{"word","start","end"}]`                                   | seconds      |
//! | `alignment`       | `characters` + `character_start_times_seconds` + `character_end_times_seconds` | seconds |
//! | `alignment`       | `chars` + `charStartTimesMs` + `charDurationsMs`             | milliseconds |
//! | `speech_marks`    | JSON-lines string (or array) of `{"time","type","value"}`    | milliseconds |
//! | `word_boundaries` | `[{"text","audio_offset","duration"}]`                       | 100-ns ticks |
//!
//! Per-character alignments are grouped into words on whitespace. Speech marks give
//! only start times: a word ends where the next `word` mark starts, the last one at
//! `end_time` (seconds) if given, else [`DEFAULT_LAST_WORD_DURATION`] after its start.
//! An optional `offset` (seconds, ≥ 0) is added to every time.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::ProtocolError;
use crate::json::Fields;

/// Duration given to the last word of `speech_marks` when `end_time` is absent (s).
pub const DEFAULT_LAST_WORD_DURATION: f64 = 0.4;
/// Ticks per second of `word_boundaries` times (1 tick = 100 ns).
pub const TICKS_PER_SECOND: f64 = 10_000_000.0;

/// The keys that select a shape of a `words` message.
const SHAPES: [&str; 4] = ["words", "alignment", "speech_marks", "word_boundaries"];

/// One spoken word with its time span in seconds on the audio clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Word {
    /// The word's text (trimmed, never empty; punctuation is kept).
    pub word: String,
    /// Start time, seconds, finite, ≥ 0.
    pub start: f64,
    /// End time, seconds, finite, ≥ `start`.
    pub end: f64,
}

impl Word {
    /// A validated word: text is trimmed and must not be empty, times must be finite,
    /// non-negative, and `end ≥ start`.
    pub fn new(word: impl AsRef<str>, start: f64, end: f64) -> Result<Self, ProtocolError> {
        Word::checked(word.as_ref(), start, end, "word")
    }

    /// Duration in seconds.
    pub fn duration(&self) -> f64 {
        self.end - self.start
    }

    /// Checks the invariants of [`Word::new`]; `location` names the word in errors.
    pub fn validate(&self, location: &str) -> Result<(), ProtocolError> {
        if self.word.trim().is_empty() {
            return Err(ProtocolError::EmptyWord {
                location: location.to_owned(),
            });
        }
        check_time(self.start, &format!("{location}.start"))?;
        check_time(self.end, &format!("{location}.end"))?;
        if self.end < self.start {
            return Err(ProtocolError::WordEndBeforeStart {
                location: location.to_owned(),
                start: self.start,
                end: self.end,
            });
        }
        Ok(())
    }

    fn checked(text: &str, start: f64, end: f64, location: &str) -> Result<Self, ProtocolError> {
        let word = Word {
            word: text.trim().to_owned(),
            start,
            end,
        };
        word.validate(location)?;
        Ok(word)
    }
}

/// Validates every word (see [`Word::validate`]); errors name `words[i]`.
pub fn validate_words(words: &[Word]) -> Result<(), ProtocolError> {
    words
        .iter()
        .enumerate()
        .try_for_each(|(i, w)| w.validate(&format!("words[{i}]")))
}

/// A time must be finite and non-negative.
fn check_time(value: f64, location: &str) -> Result<f64, ProtocolError> {
    if !value.is_finite() {
        Err(ProtocolError::NonFiniteWordTime {
            location: location.to_owned(),
        })
    } else if value < 0.0 {
        Err(ProtocolError::NegativeWordTime {
            location: location.to_owned(),
            value,
        })
    } else {
        Ok(value)
    }
}

/// Maps a generic field error inside a `words` message to [`ProtocolError::BadWords`].
fn words_error(e: ProtocolError) -> ProtocolError {
    match e {
        ProtocolError::MissingField { field } => ProtocolError::BadWords {
            field,
            reason: "missing".into(),
        },
        ProtocolError::BadField { field, reason } => ProtocolError::BadWords { field, reason },
        other => other,
    }
}

/// Decodes the JSON object of a `words` message (any shape of the module's table, with the
/// optional `offset` and `end_time`) into normalised, validated words. The object's `type`
/// key, if any, is not read: a `words` message and its body without `type` decode alike.
///
/// Errors are [`ProtocolError::BadWords`] (code `bad_words`) or word-timing errors naming the
/// word.
pub fn parse_words(object: &Map<String, Value>) -> Result<Vec<Word>, ProtocolError> {
    parse_words_message(&Fields::new(object))
}

/// Decodes the body of a `words` message (any shape) into normalised words.
pub(crate) fn parse_words_message(f: &Fields<'_>) -> Result<Vec<Word>, ProtocolError> {
    let offset = f
        .opt_f64("offset")
        .map_err(words_error)?
        .map(|v| check_time(v, "offset"))
        .transpose()?
        .unwrap_or(0.0);
    let end_time = f
        .opt_f64("end_time")
        .map_err(words_error)?
        .map(|v| check_time(v, "end_time"))
        .transpose()?;

    let present: Vec<&str> = SHAPES.into_iter().filter(|k| f.has(k)).collect();
    let words = match present.as_slice() {
        ["words"] => parse_plain(f)?,
        ["alignment"] => parse_alignment(f)?,
        ["speech_marks"] => match f.get("speech_marks") {
            Some(value) => parse_speech_marks(value, end_time)?,
            None => Vec::new(),
        },
        ["word_boundaries"] => parse_word_boundaries(f)?,
        [] => {
            return Err(ProtocolError::BadWords {
                field: "words".into(),
                reason: "expected one of `words`, `alignment`, `speech_marks`, `word_boundaries`"
                    .into(),
            });
        }
        several => {
            return Err(ProtocolError::BadWords {
                field: several.join(", "),
                reason: "a words message must carry exactly one shape".into(),
            });
        }
    };

    let words: Vec<Word> = words
        .into_iter()
        .map(|w| Word {
            start: w.start + offset,
            end: w.end + offset,
            ..w
        })
        .collect();
    // Catches overflow to infinity caused by the offset.
    validate_words(&words)?;
    Ok(words)
}

/// Shape 1: `{"words":[{"word","start","end"}]}`, seconds.
fn parse_plain(f: &Fields<'_>) -> Result<Vec<Word>, ProtocolError> {
    let array = f.req_array("words").map_err(words_error)?;
    array
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let location = format!("words[{i}]");
            let w = Fields::nested(v, location.clone()).map_err(words_error)?;
            let text = w.req_str("word").map_err(words_error)?;
            let start = w
                .opt_f64("start")
                .map_err(words_error)?
                .ok_or_else(|| words_error(w.missing("start")))?;
            let end = w
                .opt_f64("end")
                .map_err(words_error)?
                .ok_or_else(|| words_error(w.missing("end")))?;
            Word::checked(text, start, end, &location)
        })
        .collect()
}

/// A required array of strings.
fn string_array<'a>(f: &Fields<'a>, key: &str) -> Result<Vec<&'a str>, ProtocolError> {
    let array = f.req_array(key).map_err(words_error)?;
    array
        .iter()
        .enumerate()
        .map(|(i, v)| {
            v.as_str().ok_or_else(|| ProtocolError::BadWords {
                field: format!("{}[{i}]", f.path(key)),
                reason: "expected a string".into(),
            })
        })
        .collect()
}

/// A required array of finite, non-negative numbers of length `expected`.
fn time_array(f: &Fields<'_>, key: &str, expected: usize) -> Result<Vec<f64>, ProtocolError> {
    let array = f.req_array(key).map_err(words_error)?;
    if array.len() != expected {
        return Err(ProtocolError::WordArrayLengthMismatch {
            field: f.path(key),
            expected,
            found: array.len(),
        });
    }
    array
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let location = format!("{}[{i}]", f.path(key));
            let x = v.as_f64().ok_or_else(|| ProtocolError::BadWords {
                field: location.clone(),
                reason: "expected a number".into(),
            })?;
            check_time(x, &location)
        })
        .collect()
}

/// Shape 2: per-character alignment, in seconds (`characters`) or milliseconds (`chars`).
fn parse_alignment(f: &Fields<'_>) -> Result<Vec<Word>, ProtocolError> {
    let Some(a) = f.opt_object("alignment").map_err(words_error)? else {
        return Ok(Vec::new());
    };
    let (chars_key, starts, ends) = if a.has("characters") {
        let chars = string_array(&a, "characters")?;
        let starts = time_array(&a, "character_start_times_seconds", chars.len())?;
        let ends = time_array(&a, "character_end_times_seconds", chars.len())?;
        (("characters", chars), starts, ends)
    } else if a.has("chars") {
        let chars = string_array(&a, "chars")?;
        let starts_ms = time_array(&a, "charStartTimesMs", chars.len())?;
        let durations_ms = time_array(&a, "charDurationsMs", chars.len())?;
        let starts = starts_ms.iter().map(|ms| ms / 1000.0).collect();
        let ends = starts_ms
            .iter()
            .zip(&durations_ms)
            .map(|(s, d)| (s + d) / 1000.0)
            .collect();
        (("chars", chars), starts, ends)
    } else {
        return Err(ProtocolError::BadWords {
            field: "alignment".into(),
            reason: "expected `characters` + `character_start_times_seconds` + \
                     `character_end_times_seconds`, or `chars` + `charStartTimesMs` + \
                     `charDurationsMs`"
                .into(),
        });
    };
    let (key, chars) = chars_key;
    group_characters(&chars, &starts, &ends, &a.path(key))
}

/// Groups per-character timings into words: maximal runs of characters that are not
/// whitespace (an empty string counts as whitespace). A word spans from its first
/// character's start to its last character's end.
fn group_characters(
    chars: &[&str],
    starts: &[f64],
    ends: &[f64],
    field: &str,
) -> Result<Vec<Word>, ProtocolError> {
    let mut words = Vec::new();
    // (text, start, end, index of first char, index of last char)
    let mut current: Option<(String, f64, f64, usize, usize)> = None;
    let flush = |current: &mut Option<(String, f64, f64, usize, usize)>,
                 words: &mut Vec<Word>|
     -> Result<(), ProtocolError> {
        if let Some((text, start, end, a, b)) = current.take() {
            words.push(Word::checked(
                &text,
                start,
                end,
                &format!("{field}[{a}..={b}]"),
            )?);
        }
        Ok(())
    };
    for (i, ((c, &s), &e)) in chars.iter().zip(starts).zip(ends).enumerate() {
        if e < s {
            return Err(ProtocolError::WordEndBeforeStart {
                location: format!("{field}[{i}]"),
                start: s,
                end: e,
            });
        }
        if c.chars().all(char::is_whitespace) {
            flush(&mut current, &mut words)?;
            continue;
        }
        match &mut current {
            Some((text, _, end, _, last)) => {
                text.push_str(c);
                *end = e;
                *last = i;
            }
            None => current = Some(((*c).to_owned(), s, e, i, i)),
        }
    }
    flush(&mut current, &mut words)?;
    Ok(words)
}

/// Shape 3: speech marks (JSON lines or an array), times in milliseconds.
fn parse_speech_marks(value: &Value, end_time: Option<f64>) -> Result<Vec<Word>, ProtocolError> {
    let bad = |line: usize, reason: &str| ProtocolError::BadSpeechMark {
        line,
        reason: reason.to_owned(),
    };
    let marks: Vec<(usize, Value)> = match value {
        Value::String(text) => text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                serde_json::from_str::<Value>(l)
                    .map(|v| (i + 1, v))
                    .map_err(|e| bad(i + 1, &format!("malformed JSON: {e}")))
            })
            .collect::<Result<_, _>>()?,
        Value::Array(items) => items
            .iter()
            .enumerate()
            .map(|(i, v)| (i + 1, v.clone()))
            .collect(),
        _ => {
            return Err(ProtocolError::BadWords {
                field: "speech_marks".into(),
                reason: "expected a JSON-lines string or an array of objects".into(),
            });
        }
    };

    // (line, text, start seconds)
    let mut starts: Vec<(usize, &str, f64)> = Vec::new();
    for (line, mark) in &marks {
        let line = *line;
        let object = mark
            .as_object()
            .ok_or_else(|| bad(line, "expected an object"))?;
        let kind = object
            .get("type")
            .and_then(Value::as_str)
            .ok_or_else(|| bad(line, "missing string `type`"))?;
        if kind != "word" {
            continue;
        }
        let time = object
            .get("time")
            .and_then(Value::as_f64)
            .ok_or_else(|| bad(line, "missing numeric `time`"))?;
        let text = object
            .get("value")
            .and_then(Value::as_str)
            .ok_or_else(|| bad(line, "missing string `value`"))?;
        let time = check_time(time, &format!("speech_marks line {line}: time"))?;
        starts.push((line, text, time / 1000.0));
    }

    starts
        .iter()
        .enumerate()
        .map(|(k, &(line, text, start))| {
            let end = match (starts.get(k + 1), end_time) {
                (Some(&(_, _, next)), _) => next,
                (None, Some(end_time)) => end_time,
                (None, None) => start + DEFAULT_LAST_WORD_DURATION,
            };
            Word::checked(text, start, end, &format!("speech_marks line {line}"))
        })
        .collect()
}

/// Shape 4: word boundaries with 100-ns ticks.
fn parse_word_boundaries(f: &Fields<'_>) -> Result<Vec<Word>, ProtocolError> {
    let array = f.req_array("word_boundaries").map_err(words_error)?;
    let mut words = Vec::with_capacity(array.len());
    for (i, v) in array.iter().enumerate() {
        let location = format!("word_boundaries[{i}]");
        let b = Fields::nested(v, location.clone()).map_err(words_error)?;
        if let Some((kind, field)) = b.get_any(&["boundary_type", "boundaryType", "BoundaryType"]) {
            let kind = kind.as_str().ok_or_else(|| ProtocolError::BadWords {
                field,
                reason: "expected a string".into(),
            })?;
            let kind = kind.trim().to_ascii_lowercase();
            // "Word" (REST/C#), "WordBoundary" (JavaScript SDK),
            // "SpeechSynthesisBoundaryType.Word" (Python SDK `str()`).
            if kind != "word" && kind != "wordboundary" && !kind.ends_with(".word") {
                continue;
            }
        }
        let text = required(&b, &["text", "Text"], &location)?;
        let text = text.as_str().ok_or_else(|| ProtocolError::BadWords {
            field: format!("{location}.text"),
            reason: "expected a string".into(),
        })?;
        let offset = ticks(
            &b,
            &["audio_offset", "audioOffset", "AudioOffset"],
            &location,
        )?;
        let duration = ticks(&b, &["duration", "Duration"], &location)?;
        let start = offset / TICKS_PER_SECOND;
        words.push(Word::checked(
            text,
            start,
            start + duration / TICKS_PER_SECOND,
            &location,
        )?);
    }
    Ok(words)
}

/// The first present alias of a required field.
fn required<'a>(
    f: &Fields<'a>,
    aliases: &[&str],
    location: &str,
) -> Result<&'a Value, ProtocolError> {
    f.get_any(aliases)
        .map(|(v, _)| v)
        .ok_or_else(|| ProtocolError::BadWords {
            field: format!("{location}.{}", aliases[0]),
            reason: "missing".into(),
        })
}

/// A required tick count (finite, ≥ 0).
fn ticks(f: &Fields<'_>, aliases: &[&str], location: &str) -> Result<f64, ProtocolError> {
    let path = format!("{location}.{}", aliases[0]);
    let value =
        required(f, aliases, location)?
            .as_f64()
            .ok_or_else(|| ProtocolError::BadWords {
                field: path.clone(),
                reason: "expected a number of 100-ns ticks".into(),
            })?;
    check_time(value, &path)
}
