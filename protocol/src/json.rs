//! Private helpers for reading JSON objects field by field with precise errors.

use serde_json::{Map, Value};

use crate::error::ProtocolError;

/// Parses `text` as a JSON object.
pub(crate) fn parse_object(text: &str) -> Result<Map<String, Value>, ProtocolError> {
    let value: Value =
        serde_json::from_str(text).map_err(|e| ProtocolError::BadJson(e.to_string()))?;
    match value {
        Value::Object(map) => Ok(map),
        _ => Err(ProtocolError::NotAnObject),
    }
}

/// The string `"type"` of a message object.
pub(crate) fn message_type(map: &Map<String, Value>) -> Result<&str, ProtocolError> {
    map.get("type")
        .and_then(Value::as_str)
        .ok_or(ProtocolError::MissingType)
}

/// A JSON object being read, with the path prefix used in error messages.
///
/// `null` is treated exactly like an absent field.
pub(crate) struct Fields<'a> {
    map: &'a Map<String, Value>,
    prefix: String,
}

impl<'a> Fields<'a> {
    /// Reads the top-level object `map`.
    pub(crate) fn new(map: &'a Map<String, Value>) -> Self {
        Fields {
            map,
            prefix: String::new(),
        }
    }

    /// Full path of `key` for error messages.
    pub(crate) fn path(&self, key: &str) -> String {
        if self.prefix.is_empty() {
            key.to_owned()
        } else {
            format!("{}.{key}", self.prefix)
        }
    }

    /// Whether `key` is present and not `null`.
    pub(crate) fn has(&self, key: &str) -> bool {
        self.get(key).is_some()
    }

    /// The value of `key`, if present and not `null`.
    pub(crate) fn get(&self, key: &str) -> Option<&'a Value> {
        self.map.get(key).filter(|v| !v.is_null())
    }

    /// The first of `keys` that is present (used for field-name aliases).
    pub(crate) fn get_any(&self, keys: &[&str]) -> Option<(&'a Value, String)> {
        keys.iter()
            .find_map(|k| self.get(k).map(|v| (v, self.path(k))))
    }

    /// A [`ProtocolError::BadField`] for `key`.
    pub(crate) fn bad(&self, key: &str, reason: impl Into<String>) -> ProtocolError {
        ProtocolError::BadField {
            field: self.path(key),
            reason: reason.into(),
        }
    }

    /// A [`ProtocolError::MissingField`] for `key`.
    pub(crate) fn missing(&self, key: &str) -> ProtocolError {
        ProtocolError::MissingField {
            field: self.path(key),
        }
    }

    /// An optional non-negative integer.
    pub(crate) fn opt_u64(&self, key: &str) -> Result<Option<u64>, ProtocolError> {
        self.get(key)
            .map(|v| {
                v.as_u64()
                    .ok_or_else(|| self.bad(key, "expected a non-negative integer"))
            })
            .transpose()
    }

    /// A required non-negative integer.
    pub(crate) fn req_u64(&self, key: &str) -> Result<u64, ProtocolError> {
        self.opt_u64(key)?.ok_or_else(|| self.missing(key))
    }

    /// An optional non-negative integer that must fit a `u32`.
    pub(crate) fn opt_u32(&self, key: &str) -> Result<Option<u32>, ProtocolError> {
        self.opt_u64(key)?
            .map(|v| u32::try_from(v).map_err(|_| self.bad(key, "integer too large")))
            .transpose()
    }

    /// An optional number (integer or float).
    pub(crate) fn opt_f64(&self, key: &str) -> Result<Option<f64>, ProtocolError> {
        self.get(key)
            .map(|v| v.as_f64().ok_or_else(|| self.bad(key, "expected a number")))
            .transpose()
    }

    /// An optional boolean.
    pub(crate) fn opt_bool(&self, key: &str) -> Result<Option<bool>, ProtocolError> {
        self.get(key)
            .map(|v| {
                v.as_bool()
                    .ok_or_else(|| self.bad(key, "expected a boolean"))
            })
            .transpose()
    }

    /// An optional string.
    pub(crate) fn opt_str(&self, key: &str) -> Result<Option<&'a str>, ProtocolError> {
        self.get(key)
            .map(|v| v.as_str().ok_or_else(|| self.bad(key, "expected a string")))
            .transpose()
    }

    /// A required string.
    pub(crate) fn req_str(&self, key: &str) -> Result<&'a str, ProtocolError> {
        self.opt_str(key)?.ok_or_else(|| self.missing(key))
    }

    /// An optional array.
    pub(crate) fn opt_array(&self, key: &str) -> Result<Option<&'a Vec<Value>>, ProtocolError> {
        self.get(key)
            .map(|v| {
                v.as_array()
                    .ok_or_else(|| self.bad(key, "expected an array"))
            })
            .transpose()
    }

    /// A required array.
    pub(crate) fn req_array(&self, key: &str) -> Result<&'a Vec<Value>, ProtocolError> {
        self.opt_array(key)?.ok_or_else(|| self.missing(key))
    }

    /// An optional nested object, read with the path prefix `key`.
    pub(crate) fn opt_object(&self, key: &str) -> Result<Option<Fields<'a>>, ProtocolError> {
        self.get(key)
            .map(|v| {
                v.as_object()
                    .map(|map| Fields {
                        map,
                        prefix: self.path(key),
                    })
                    .ok_or_else(|| self.bad(key, "expected an object"))
            })
            .transpose()
    }

    /// A nested object found elsewhere (e.g. an array element), with an explicit path.
    pub(crate) fn nested(value: &'a Value, path: String) -> Result<Fields<'a>, ProtocolError> {
        match value.as_object() {
            Some(map) => Ok(Fields { map, prefix: path }),
            None => Err(ProtocolError::BadField {
                field: path,
                reason: "expected an object".into(),
            }),
        }
    }
}
