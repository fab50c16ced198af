//! The word timings of a request: a `words` part (any shape of the websocket's `words`
//! message) or a Praat `textgrid` part.

use mambatalk_model::data::textgrid::{TextGrid, TierKind};
use mambatalk_protocol::{Word, parse_words};
use serde_json::{Map, Value};

use crate::error::ApiError;

/// Normalises a `words` part into words: our `[{word,start,end}]` array, any object shape of a
/// websocket `words` message (`words`, `alignment`, `speech_marks`, `word_boundaries`, with
/// `offset` / `end_time`), or raw JSON-lines speech marks.
pub fn parse_words_part(text: &str) -> Result<Vec<Word>, ApiError> {
    let bad = |e: &dyn std::fmt::Display| ApiError::BadWords(format!("invalid `words`: {e}"));
    let object = match serde_json::from_str::<Value>(text) {
        Ok(Value::Array(words)) => Map::from_iter([("words".to_owned(), Value::Array(words))]),
        Ok(Value::Object(object)) => object,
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
                .all(|l| serde_json::from_str::<Value>(l).is_ok());
            if !lines_ok {
                return Err(bad(&e));
            }
            Map::from_iter([("speech_marks".to_owned(), Value::String(text.to_owned()))])
        }
        Err(e) => return Err(bad(&e)),
    };
    parse_words(&object).map_err(|e| bad(&e))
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
