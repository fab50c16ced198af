//! The word timings of a request: a `words` part (any shape of the websocket's `words`
//! message) or a Praat `textgrid` part.

use mambatalk_model::data::textgrid::{TextGrid, TierKind};
use mambatalk_protocol::{ClientMessage, Word};
use serde_json::json;

use crate::error::ApiError;

/// Normalises a `words` part into words: our `[{word,start,end}]` array, any object shape of a
/// websocket `words` message (`words`, `alignment`, `speech_marks`, `word_boundaries`, with
/// `offset` / `end_time`), or raw JSON-lines speech marks.
pub fn parse_words_part(text: &str) -> Result<Vec<Word>, ApiError> {
    let bad = |e: &dyn std::fmt::Display| ApiError::BadWords(format!("invalid `words`: {e}"));
    let message = match serde_json::from_str::<serde_json::Value>(text) {
        Ok(serde_json::Value::Array(words)) => json!({"type": "words", "words": words}),
        Ok(serde_json::Value::Object(mut object)) => {
            object.insert("type".into(), json!("words"));
            serde_json::Value::Object(object)
        }
        Ok(_) => {
            return Err(bad(
                &"expected a JSON array of words, a JSON object or JSON-lines speech marks",
            ));
        }
        // Several JSON objects, one per line: speech marks as TTS engines write them.
        Err(e) if text.lines().filter(|l| !l.trim().is_empty()).count() > 1 => {
            let lines_ok = text
                .lines()
                .filter(|l| !l.trim().is_empty())
                .all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok());
            if !lines_ok {
                return Err(bad(&e));
            }
            json!({"type": "words", "speech_marks": text})
        }
        Err(e) => return Err(bad(&e)),
    };
    match ClientMessage::from_json(&message.to_string()) {
        Ok(ClientMessage::Words(words)) => Ok(words),
        Ok(other) => Err(ApiError::Internal(format!(
            "words normalised to a `{}` message",
            other.type_name()
        ))),
        Err(e) => Err(bad(&e)),
    }
}

/// Words of a Praat TextGrid: the interval tier named `words` (or `word`, any case), else the
/// first interval tier; empty (silence) intervals are skipped.
pub fn parse_textgrid_part(bytes: &[u8]) -> Result<Vec<Word>, ApiError> {
    let grid = TextGrid::parse_bytes(bytes)
        .map_err(|e| ApiError::BadTextGrid(format!("invalid `textgrid`: {e}")))?;
    let intervals = |t: &&mambatalk_model::data::textgrid::Tier| t.kind == TierKind::Interval;
    let tier = grid
        .tiers
        .iter()
        .filter(intervals)
        .find(|t| {
            t.name.trim().eq_ignore_ascii_case("words")
                || t.name.trim().eq_ignore_ascii_case("word")
        })
        .or_else(|| grid.tiers.iter().find(intervals))
        .ok_or_else(|| ApiError::BadTextGrid("invalid `textgrid`: no interval tier".into()))?;
    tier.intervals
        .iter()
        .enumerate()
        .filter(|(_, iv)| !iv.text.trim().is_empty())
        .map(|(i, iv)| {
            let w = Word {
                word: iv.text.trim().to_owned(),
                start: iv.xmin,
                end: iv.xmax,
            };
            w.validate(&format!("tier {:?} interval {}", tier.name, i + 1))
                .map(|()| w)
                .map_err(|e| ApiError::BadTextGrid(format!("invalid `textgrid`: {e}")))
        })
        .collect()
}

/// At most [`MAX_PENDING_WORDS`] words per request (a live session holds no more either).
pub(super) fn check_word_count(words: &[Word]) -> Result<(), ApiError> {
    use mambatalk_model::stream::session::MAX_PENDING_WORDS;
    if words.len() > MAX_PENDING_WORDS {
        return Err(ApiError::BadWords(format!(
            "{} words: at most {MAX_PENDING_WORDS} per request",
            words.len()
        )));
    }
    Ok(())
}
