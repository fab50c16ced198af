//! Client → server text messages: [`ClientMessage`] and its parts.
//!
//! [`ClientMessage::from_json`] is what a server calls on every text message. It
//! reports the most precise error it can: [`ProtocolError::BadJson`] for text that is
//! not a JSON object with a string `type`, [`ProtocolError::UnknownType`] for an
//! unknown `type`, and a field-specific error (naming the field) otherwise. `null` is
//! treated as an absent field; unknown fields are ignored (forward compatibility).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::audio::{AudioEncoding, AudioFormat};
use crate::error::ProtocolError;
use crate::frames::{ChannelGroup, ChannelSet, FrameLayout};
use crate::json::{Fields, message_type, parse_object};
use crate::rotation::{QUATERNION_ORDER, RotationFormat};
use crate::words::{Word, parse_words_message};
use crate::{
    MAX_CHANNELS, MAX_INTENSITY, MAX_SAMPLE_RATE, MAX_SEED, MAX_SPEAKER_ID, MAX_SPEAKER_NAME_BYTES,
    MAX_WORD_WAIT_MS, MIN_SAMPLE_RATE, PROTOCOL_VERSION,
};

/// How the server sends frame batches (`start.format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputFormat {
    /// JSON `frames` text messages.
    #[default]
    Json,
    /// Binary `MTF1` messages.
    Binary,
}

impl OutputFormat {
    /// The wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            OutputFormat::Json => "json",
            OutputFormat::Binary => "binary",
        }
    }
}

impl fmt::Display for OutputFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for OutputFormat {
    type Err = ProtocolError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "json" => Ok(OutputFormat::Json),
            "binary" => Ok(OutputFormat::Binary),
            other => Err(ProtocolError::BadField {
                field: "format".into(),
                reason: format!(
                    "unknown output format {other:?} (expected \"json\" or \"binary\")"
                ),
            }),
        }
    }
}

/// The speaker style to imitate: a training speaker id or a server-known name.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Speaker {
    /// Speaker id `0..=`[`MAX_SPEAKER_ID`].
    Id(u32),
    /// A name the server maps to an id (1..=64 bytes, trimmed).
    Name(String),
}

impl Speaker {
    /// Checks the id range or the name length; `field` names the field in errors.
    pub fn validate(&self, field: &str) -> Result<(), ProtocolError> {
        let bad = |reason: String| ProtocolError::BadField {
            field: field.to_owned(),
            reason,
        };
        match self {
            Speaker::Id(id) if *id > MAX_SPEAKER_ID => Err(bad(format!(
                "speaker id {id} out of range 0..={MAX_SPEAKER_ID}"
            ))),
            Speaker::Name(name) if name.trim().is_empty() => Err(bad("empty speaker name".into())),
            Speaker::Name(name) if name.len() > MAX_SPEAKER_NAME_BYTES => Err(bad(format!(
                "speaker name longer than {MAX_SPEAKER_NAME_BYTES} bytes"
            ))),
            _ => Ok(()),
        }
    }

    fn parse(f: &Fields<'_>, key: &str) -> Result<Option<Self>, ProtocolError> {
        let speaker = match f.get(key) {
            None => return Ok(None),
            Some(Value::Number(n)) => match n.as_u64().and_then(|v| u32::try_from(v).ok()) {
                Some(id) => Speaker::Id(id),
                None => {
                    return Err(f.bad(
                        key,
                        format!("speaker id must be an integer 0..={MAX_SPEAKER_ID}"),
                    ));
                }
            },
            Some(Value::String(name)) => Speaker::Name(name.trim().to_owned()),
            Some(_) => {
                return Err(f.bad(
                    key,
                    format!("expected an integer 0..={MAX_SPEAKER_ID} or a string"),
                ));
            }
        };
        speaker.validate(&f.path(key))?;
        Ok(Some(speaker))
    }
}

/// Checks an intensity value (finite, `0.0..=`[`MAX_INTENSITY`]); `field` names the field in
/// errors ([`ProtocolError::BadField`]).
pub fn validate_intensity(value: f32, field: &str) -> Result<(), ProtocolError> {
    if value.is_finite() && (0.0..=MAX_INTENSITY).contains(&value) {
        Ok(())
    } else {
        Err(ProtocolError::BadField {
            field: field.to_owned(),
            reason: format!("intensity {value} out of range 0.0..={MAX_INTENSITY}"),
        })
    }
}

fn parse_intensity(f: &Fields<'_>, key: &str) -> Result<Option<f32>, ProtocolError> {
    let Some(v) = f.opt_f64(key)? else {
        return Ok(None);
    };
    if !(0.0..=f64::from(MAX_INTENSITY)).contains(&v) {
        return Err(f.bad(
            key,
            format!("intensity {v} out of range 0.0..={MAX_INTENSITY}"),
        ));
    }
    let v = v as f32;
    validate_intensity(v, &f.path(key))?;
    Ok(Some(v))
}

/// What the client wants to receive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct OutputOptions {
    /// JSON or binary frame batches (`start.format`, default `json`).
    pub format: OutputFormat,
    /// Rotation encoding (`start.rotation`, default `axis_angle`).
    pub rotation: RotationFormat,
    /// Channel groups (`start.body` … `start.joint_positions`).
    pub channels: ChannelSet,
}

impl OutputOptions {
    /// The frame layout these options produce.
    pub fn layout(&self) -> FrameLayout {
        FrameLayout::new(self.channels, self.rotation)
    }
}

/// A request to continue a session after a dropped connection (`start.resume`).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Resume {
    /// The `session_id` from the original `ready`.
    pub session_id: String,
    /// Index of the last frame the client received, `None` if it received none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_frame: Option<u64>,
}

impl Resume {
    /// The first frame the server must (re)send: `last_frame + 1`, or 0.
    pub fn next_frame(&self) -> u64 {
        self.last_frame.map_or(0, |f| f.saturating_add(1))
    }
}

/// The `start` message: opens a session.
#[derive(Debug, Clone, PartialEq)]
pub struct Start {
    /// Sample rate, channels and encoding of the binary audio messages.
    pub audio: AudioFormat,
    /// Output format, rotation encoding and channel groups.
    pub output: OutputOptions,
    /// Speaker style; server default if `None`.
    pub speaker: Option<Speaker>,
    /// Motion intensity `0.0..=2.0`; 1.0 if `None`.
    pub intensity: Option<f32>,
    /// Authentication token (alternative to an `Authorization: Bearer` header).
    pub token: Option<String>,
    /// Longest wait for word timings before generating a frame, in ms of further audio
    /// (`0..=`[`MAX_WORD_WAIT_MS`]); 0 if `None`.
    pub word_wait_ms: Option<u32>,
    /// Seed of the model's sampler (`0..=`[`MAX_SEED`]); 0 if `None`. The same audio, words
    /// and seed give the same motion; another seed, other motion of the same kind.
    pub seed: Option<u64>,
    /// Continue an earlier session instead of starting a new one.
    pub resume: Option<Resume>,
}

impl Start {
    /// A `start` for `audio` with default output options and nothing optional.
    pub fn new(audio: AudioFormat) -> Self {
        Start {
            audio,
            output: OutputOptions::default(),
            speaker: None,
            intensity: None,
            token: None,
            word_wait_ms: None,
            seed: None,
            resume: None,
        }
    }

    /// Checks every range constraint (those [`ClientMessage::from_json`] enforces).
    pub fn validate(&self) -> Result<(), ProtocolError> {
        self.audio.validate()?;
        if self.output.channels.is_empty() {
            return Err(no_channel_group());
        }
        if let Some(speaker) = &self.speaker {
            speaker.validate("speaker")?;
        }
        if let Some(intensity) = self.intensity {
            validate_intensity(intensity, "intensity")?;
        }
        if let Some(ms) = self.word_wait_ms
            && ms > MAX_WORD_WAIT_MS
        {
            return Err(ProtocolError::BadField {
                field: "word_wait_ms".into(),
                reason: format!("{ms} exceeds {MAX_WORD_WAIT_MS}"),
            });
        }
        if let Some(seed) = self.seed
            && seed > MAX_SEED
        {
            return Err(ProtocolError::BadField {
                field: "seed".into(),
                reason: format!("{seed} exceeds {MAX_SEED}"),
            });
        }
        if let Some(resume) = &self.resume
            && resume.session_id.is_empty()
        {
            return Err(ProtocolError::BadField {
                field: "resume.session_id".into(),
                reason: "empty session id".into(),
            });
        }
        Ok(())
    }

    fn parse(f: &Fields<'_>) -> Result<Self, ProtocolError> {
        // The version comes first so that a client of another version gets
        // `unsupported_version` rather than an error about a field it does not know.
        let version = f.req_u64("version")?;
        if version != u64::from(PROTOCOL_VERSION) {
            return Err(ProtocolError::UnsupportedVersion { found: version });
        }
        let audio = parse_audio_format(f)?;
        let output = parse_output(f)?;
        let speaker = Speaker::parse(f, "speaker")?;
        let intensity = parse_intensity(f, "intensity")?;
        let token = f.opt_str("token")?.map(str::to_owned);
        let word_wait_ms = f.opt_u32("word_wait_ms")?;
        if let Some(ms) = word_wait_ms
            && ms > MAX_WORD_WAIT_MS
        {
            return Err(f.bad("word_wait_ms", format!("{ms} exceeds {MAX_WORD_WAIT_MS}")));
        }
        let seed = f.opt_u64("seed")?;
        if let Some(seed) = seed
            && seed > MAX_SEED
        {
            return Err(f.bad("seed", format!("{seed} exceeds {MAX_SEED}")));
        }
        let resume = match f.opt_object("resume")? {
            None => None,
            Some(r) => {
                let session_id = r.req_str("session_id")?;
                if session_id.is_empty() {
                    return Err(r.bad("session_id", "empty session id"));
                }
                Some(Resume {
                    session_id: session_id.to_owned(),
                    last_frame: r.opt_u64("last_frame")?,
                })
            }
        };
        Ok(Start {
            audio,
            output,
            speaker,
            intensity,
            token,
            word_wait_ms,
            seed,
            resume,
        })
    }
}

/// `sample_rate`, `channels` and `encoding` of a `start` message.
fn parse_audio_format(f: &Fields<'_>) -> Result<AudioFormat, ProtocolError> {
    let sample_rate = f.req_u64("sample_rate")?;
    let sample_rate = u32::try_from(sample_rate)
        .ok()
        .filter(|r| (MIN_SAMPLE_RATE..=MAX_SAMPLE_RATE).contains(r))
        .ok_or(ProtocolError::UnsupportedSampleRate { found: sample_rate })?;
    let channels = f.opt_u64("channels")?.unwrap_or(1);
    let channels = u16::try_from(channels)
        .ok()
        .filter(|c| (1..=MAX_CHANNELS).contains(c))
        .ok_or(ProtocolError::BadChannels { found: channels })?;
    let encoding = match f.opt_str("encoding")? {
        Some(name) => name.parse::<AudioEncoding>()?,
        None => AudioEncoding::default(),
    };
    Ok(AudioFormat {
        sample_rate,
        channels,
        encoding,
    })
}

/// `rotation`, `quaternion_order`, `format` and the channel-group switches of a `start`
/// message.
fn parse_output(f: &Fields<'_>) -> Result<OutputOptions, ProtocolError> {
    let rotation = match f.opt_str("rotation")? {
        Some(name) => name
            .parse::<RotationFormat>()
            .map_err(|e| f.bad("rotation", e.to_string()))?,
        None => RotationFormat::default(),
    };
    if let Some(order) = f.opt_str("quaternion_order")?
        && order != QUATERNION_ORDER
    {
        return Err(f.bad(
            "quaternion_order",
            format!("only {QUATERNION_ORDER:?} is supported, got {order:?}"),
        ));
    }
    let format = match f.opt_str("format")? {
        Some(name) => name.parse::<OutputFormat>()?,
        None => OutputFormat::default(),
    };
    let mut channel_set = ChannelSet::default();
    for group in ChannelGroup::ALL {
        if let Some(on) = f.opt_bool(group.name())? {
            channel_set.set(group, on);
        }
    }
    if channel_set.is_empty() {
        return Err(no_channel_group());
    }
    Ok(OutputOptions {
        format,
        rotation,
        channels: channel_set,
    })
}

fn no_channel_group() -> ProtocolError {
    ProtocolError::BadField {
        field: "body/hands/face/trans/contacts/joint_positions/vrm".into(),
        reason: "at least one channel group must be enabled".into(),
    }
}

/// The `control` message: changes generation parameters from the next frame on.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Control {
    /// New speaker style.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speaker: Option<Speaker>,
    /// New intensity, `0.0..=2.0`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intensity: Option<f32>,
}

impl Control {
    fn parse(f: &Fields<'_>) -> Result<Self, ProtocolError> {
        let control = Control {
            speaker: Speaker::parse(f, "speaker")?,
            intensity: parse_intensity(f, "intensity")?,
        };
        if control.speaker.is_none() && control.intensity.is_none() {
            return Err(ProtocolError::BadField {
                field: "speaker/intensity".into(),
                reason: "a control message must set `speaker` and/or `intensity`".into(),
            });
        }
        Ok(control)
    }
}

/// A client → server text message.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientMessage {
    /// `start`: open (or resume) a session. Must be the first message.
    Start(Start),
    /// `words`: word timings, normalised to seconds on the audio clock.
    Words(Vec<Word>),
    /// `end`: no more audio; the server flushes, sends `done` and `status`.
    End,
    /// `interrupt`: playback stopped; the avatar returns to rest.
    Interrupt,
    /// `control`: change speaker and/or intensity.
    Control(Control),
    /// `ping`: the server answers `pong` with the same `id`.
    Ping {
        /// Opaque id echoed in the `pong`.
        id: Option<u64>,
    },
}

impl ClientMessage {
    /// The `"type"` of the message.
    pub const fn type_name(&self) -> &'static str {
        match self {
            ClientMessage::Start(_) => "start",
            ClientMessage::Words(_) => "words",
            ClientMessage::End => "end",
            ClientMessage::Interrupt => "interrupt",
            ClientMessage::Control(_) => "control",
            ClientMessage::Ping { .. } => "ping",
        }
    }

    /// Decodes and validates a client text message.
    pub fn from_json(text: &str) -> Result<Self, ProtocolError> {
        let map = parse_object(text)?;
        let f = Fields::new(&map);
        match message_type(&map)? {
            "start" => Ok(ClientMessage::Start(Start::parse(&f)?)),
            "words" => Ok(ClientMessage::Words(parse_words_message(&f)?)),
            "end" => Ok(ClientMessage::End),
            "interrupt" => Ok(ClientMessage::Interrupt),
            "control" => Ok(ClientMessage::Control(Control::parse(&f)?)),
            "ping" => Ok(ClientMessage::Ping {
                id: f.opt_u64("id")?,
            }),
            other => Err(ProtocolError::UnknownType(other.to_owned())),
        }
    }

    /// Encodes the message as JSON (`words` always in the plain seconds shape).
    pub fn to_json(&self) -> String {
        let wire = match self {
            ClientMessage::Start(s) => ClientWire::Start(StartWire {
                version: PROTOCOL_VERSION,
                sample_rate: s.audio.sample_rate,
                channels: s.audio.channels,
                encoding: s.audio.encoding,
                rotation: s.output.rotation,
                format: s.output.format,
                body: s.output.channels.body,
                hands: s.output.channels.hands,
                face: s.output.channels.face,
                trans: s.output.channels.trans,
                contacts: s.output.channels.contacts,
                joint_positions: s.output.channels.joint_positions,
                vrm: s.output.channels.vrm,
                speaker: s.speaker.as_ref(),
                intensity: s.intensity,
                token: s.token.as_deref(),
                word_wait_ms: s.word_wait_ms,
                seed: s.seed,
                resume: s.resume.as_ref(),
            }),
            ClientMessage::Words(words) => ClientWire::Words { words },
            ClientMessage::End => ClientWire::End,
            ClientMessage::Interrupt => ClientWire::Interrupt,
            ClientMessage::Control(c) => ClientWire::Control(c),
            ClientMessage::Ping { id } => ClientWire::Ping { id: *id },
        };
        crate::json_string(&wire)
    }
}

impl From<Start> for ClientMessage {
    fn from(start: Start) -> Self {
        ClientMessage::Start(start)
    }
}

impl From<Control> for ClientMessage {
    fn from(control: Control) -> Self {
        ClientMessage::Control(control)
    }
}

#[derive(Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum ClientWire<'a> {
    Start(StartWire<'a>),
    Words {
        words: &'a [Word],
    },
    End,
    Interrupt,
    Control(&'a Control),
    Ping {
        #[serde(skip_serializing_if = "Option::is_none")]
        id: Option<u64>,
    },
}

#[derive(Serialize)]
struct StartWire<'a> {
    version: u32,
    sample_rate: u32,
    channels: u16,
    encoding: AudioEncoding,
    rotation: RotationFormat,
    format: OutputFormat,
    body: bool,
    hands: bool,
    face: bool,
    trans: bool,
    contacts: bool,
    joint_positions: bool,
    // Sent only when on, so that a `start` without the VRM group reads as it always did.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    vrm: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    speaker: Option<&'a Speaker>,
    #[serde(skip_serializing_if = "Option::is_none")]
    intensity: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    token: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    word_wait_ms: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    seed: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    resume: Option<&'a Resume>,
}
