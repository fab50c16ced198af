//! The word vocabulary and per-frame word alignment (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/build_vocab.py `Vocab`,
//! `dataloaders/build_vocab.py`, `beat_sep_lower.py`).
//!
//! Indices 0..4 are the special tokens PAD, SOS, EOS, UNK; words follow from 4 in the order
//! they were first indexed. As in the official `Vocab`, `word2index` holds only real words
//! (the specials live in `index2word` alone). The official `vocab.pkl` is never unpickled
//! here: convert its `word2index` dict to JSON offline (`json.dump(vocab.word2index, f)`) and
//! read it with [`Vocab::from_json`].

use std::collections::HashMap;
use std::path::Path;

use super::textgrid::{Interval, TextGrid};
use super::{DataError, Result};
use crate::motion::FPS;

/// Padding / no word (also used for the `" "` mark).
pub const PAD: u32 = 0;
/// Start of sentence (unused by MambaTalk).
pub const SOS: u32 = 1;
/// End of sentence (unused by MambaTalk).
pub const EOS: u32 = 2;
/// Unknown word, and frames past the end of the alignment.
pub const UNK: u32 = 3;
/// Names of the special tokens, by index.
pub const SPECIAL_TOKENS: [&str; 4] = ["<PAD>", "<SOS>", "<EOS>", "<UNK>"];

/// A word vocabulary.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Vocab {
    /// Word -> index (real words only, indices >= 4).
    pub word2index: HashMap<String, u32>,
    /// Index -> word, including the four special tokens at 0..4.
    pub index2word: Vec<String>,
}

impl Default for Vocab {
    fn default() -> Self {
        Self::new()
    }
}

impl Vocab {
    /// A vocabulary holding only the special tokens.
    pub fn new() -> Self {
        Self {
            word2index: HashMap::new(),
            index2word: SPECIAL_TOKENS.iter().map(|s| (*s).to_owned()).collect(),
        }
    }

    /// Number of indices in use, special tokens included (the official `n_words`).
    pub fn n_words(&self) -> usize {
        self.index2word.len()
    }

    /// Adds `word` if new and returns its index.
    pub fn add_word(&mut self, word: &str) -> u32 {
        if let Some(&i) = self.word2index.get(word) {
            return i;
        }
        let i = self.index2word.len() as u32;
        self.word2index.insert(word.to_owned(), i);
        self.index2word.push(word.to_owned());
        i
    }

    /// Indexes every mark of tier 0 of each TextGrid, in order, the empty silence mark `""`
    /// included (as `index_words_from_textgrid` does). TextGrids without tiers add nothing.
    pub fn build_from_textgrids<'a>(grids: impl IntoIterator<Item = &'a TextGrid>) -> Self {
        let mut vocab = Self::new();
        for grid in grids {
            for interval in grid.tiers.first().map_or(&[][..], |t| &t.intervals) {
                vocab.add_word(&interval.text);
            }
        }
        vocab
    }

    /// Index of `word` used verbatim (no case folding), [`UNK`] if absent.
    pub fn index(&self, word: &str) -> u32 {
        self.word2index.get(word).copied().unwrap_or(UNK)
    }

    /// Reads a JSON object `{word: index}` (or `{"word2index": {word: index}}`) holding the
    /// indices `4..4+n` of `n` words once each (the four special tokens may also appear at
    /// their own indices).
    ///
    /// # Errors
    /// [`DataError::Read`] if the file cannot be read, [`DataError::Vocab`] if it is not such
    /// an object.
    pub fn from_json(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| DataError::Read {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        Self::from_json_str(&text).map_err(|reason| DataError::Vocab {
            path: path.to_path_buf(),
            reason,
        })
    }

    /// Parses the JSON form described in [`Vocab::from_json`]; the error is a description.
    pub fn from_json_str(text: &str) -> std::result::Result<Self, String> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
        let mut map = match value {
            serde_json::Value::Object(map) => map,
            _ => return Err("expected a JSON object {word: index}".into()),
        };
        if map.len() == 1
            && let Some(serde_json::Value::Object(inner)) = map.get("word2index")
        {
            map = inner.clone();
        }
        let mut words = Vec::with_capacity(map.len());
        for (word, index) in map {
            let index = index.as_u64().ok_or_else(|| {
                format!("index of `{word}` is not a non-negative integer: {index}")
            })?;
            match SPECIAL_TOKENS.get(index as usize) {
                Some(&special) if special == word => {}
                Some(&special) => {
                    return Err(format!(
                        "`{word}` has index {index}, reserved for {special}"
                    ));
                }
                None => words.push((word, index)),
            }
        }
        // n distinct words in 4..4+n, none twice: the indices are contiguous.
        let end = SPECIAL_TOKENS.len() + words.len();
        let mut vocab = Self::new();
        vocab.index2word.resize(end, String::new());
        let mut used = vec![false; end];
        for (word, index) in words {
            let slot = usize::try_from(index).ok().filter(|&i| i < end).ok_or_else(|| {
                format!("index {index} of `{word}` is out of range: {} words must use the indices 4..{end}", end - SPECIAL_TOKENS.len())
            })?;
            if std::mem::replace(&mut used[slot], true) {
                return Err(format!(
                    "index {index} is used twice (`{}` and `{word}`)",
                    vocab.index2word[slot]
                ));
            }
            vocab.index2word[slot] = word.clone();
            vocab.word2index.insert(word, slot as u32);
        }
        Ok(vocab)
    }

    /// The JSON object `{word: index}`, one word per line in index order.
    pub fn to_json_string(&self) -> String {
        let mut words: Vec<(&String, u32)> = self.word2index.iter().map(|(w, &i)| (w, i)).collect();
        words.sort_by_key(|&(_, i)| i);
        let lines: Vec<String> = words
            .iter()
            .map(|(w, i)| format!("  {}: {i}", serde_json::Value::String((*w).clone())))
            .collect();
        if lines.is_empty() {
            "{}\n".to_owned()
        } else {
            format!("{{\n{}\n}}\n", lines.join(",\n"))
        }
    }

    /// Writes [`Vocab::to_json_string`] to `path`.
    ///
    /// # Errors
    /// [`DataError::Read`] naming the file if it cannot be written.
    pub fn to_json(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        std::fs::write(path, self.to_json_string()).map_err(|e| DataError::Read {
            path: path.to_path_buf(),
            reason: format!("cannot write: {e}"),
        })
    }
}

/// One word id per frame (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L536-L567). Frame `i` is the instant `t = i / 30`; the first
/// interval (in file order) with `xmin <= t <= xmax` gives its word: the mark `" "` (one space)
/// is [`PAD`], any other mark is looked up verbatim ([`UNK`] if absent). A frame no interval
/// contains (past the end) is [`UNK`].
///
/// Shapes: `intervals` (tier 0) -> `[frames]`.
pub fn align_words(intervals: &[Interval], vocab: &Vocab, frames: usize) -> Vec<u32> {
    (0..frames)
        .map(|i| {
            let t = i as f64 / FPS as f64;
            match intervals.iter().find(|iv| iv.xmin <= t && t <= iv.xmax) {
                Some(iv) if iv.text == " " => PAD,
                Some(iv) => vocab.index(&iv.text),
                None => UNK,
            }
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn iv(xmin: f64, xmax: f64, text: &str) -> Interval {
        Interval {
            xmin,
            xmax,
            text: text.into(),
        }
    }

    #[test]
    fn alignment_follows_the_reference_rules() {
        let mut vocab = Vocab::new();
        let hello = vocab.add_word("hello");
        let silence = vocab.add_word("");
        // Frame 15 is t = 0.5: on the boundary, the earlier interval wins.
        let ivs = [
            iv(0.0, 0.5, ""),
            iv(0.5, 1.0, "hello"),
            iv(1.0, 1.1, " "),
            iv(1.1, 1.2, "Hello"),
        ];
        let w = align_words(&ivs, &vocab, 40);
        assert_eq!(w[0], silence);
        assert_eq!(w[15], silence);
        assert_eq!(w[16], hello);
        assert_eq!(w[30], hello);
        assert_eq!(w[31], PAD);
        assert_eq!(w[34], UNK, "case is not folded");
        assert_eq!(w[37], UNK, "past the end");
    }

    #[test]
    fn json_round_trip_and_errors() {
        let mut vocab = Vocab::new();
        for w in ["", "a", "say \"hi\"", "caf\u{e9}"] {
            vocab.add_word(w);
        }
        let back = Vocab::from_json_str(&vocab.to_json_string()).unwrap();
        assert_eq!(back, vocab);
        let wrapped = Vocab::from_json_str(r#"{"word2index": {"x": 4, "<PAD>": 0}}"#).unwrap();
        assert_eq!(wrapped.index("x"), 4);
        assert!(
            Vocab::from_json_str(r#"{"x": 6}"#)
                .unwrap_err()
                .contains("out of range")
        );
        assert!(
            Vocab::from_json_str(r#"{"": 4, "y": 4}"#)
                .unwrap_err()
                .contains("twice")
        );
        assert!(
            Vocab::from_json_str(r#"{"x": 2}"#)
                .unwrap_err()
                .contains("reserved")
        );
        assert!(
            Vocab::from_json_str(r#"{"x": 5, "y": 5}"#)
                .unwrap_err()
                .contains("twice")
        );
        assert!(Vocab::from_json_str("[1]").is_err());
        assert!(Vocab::from_json_str(r#"{"x": -1}"#).is_err());
    }
}
