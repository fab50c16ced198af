//! Output frames: channel groups, the per-frame float layout, and [`FrameBatch`] with
//! its JSON and binary codecs.
//!
//! A frame is a flat vector of `f32`. The channel groups the client enabled appear in
//! the fixed order of [`ChannelGroup::ALL`]:
//!
//! | group             | items | floats per item | content                                  |
//! |-------------------|-------|-----------------|------------------------------------------|
//! | `body`            | 25    | rotation (3/4/6/9) | joints 0–24 (body, jaw, eyes)         |
//! | `hands`           | 30    | rotation        | joints 25–54 (left then right hand)      |
//! | `face`            | 100   | 1               | expression coefficients                  |
//! | `trans`           | 1     | 3               | root translation x, y, z (metres)        |
//! | `contacts`        | 4     | 1               | foot contact probabilities               |
//! | `joint_positions` | 55    | 3               | joint positions x, y, z (metres)         |
//! | `vrm`             | 57    | 4               | VRM bones, hips, expressions ([`crate::vrm`]) |
//!
//! A [`FrameBatch`] holds consecutive frames `first .. first + count` with their time
//! codes (see [`crate::clock`]) and is sent either as a JSON `frames` message or as a
//! binary message (`MTF1` header, see [`FrameBatch::to_binary`]).

use std::ops::Range;

use crate::clock::time_code;
use crate::error::ProtocolError;
use crate::rotation::RotationFormat;
use crate::skeleton::{MotionFrame, NUM_BODY_JOINTS};

mod groups;
pub use groups::{ChannelGroup, ChannelSet};

/// Magic bytes opening every binary frame batch.
pub const FRAME_MAGIC: [u8; 4] = *b"MTF1";
/// Version of the binary frame format (bytes 4–5).
pub const FRAME_FORMAT_VERSION: u16 = 1;
/// Size of the fixed binary header in bytes.
pub const FRAME_HEADER_LEN: usize = 24;
/// Mask of the flag bits that select channel groups (bits 0–6).
pub const FLAGS_GROUP_MASK: u16 = 0x007f;
/// Mask of the flag bits holding the rotation format code (bits 8–9).
pub const FLAGS_ROTATION_MASK: u16 = 0x0300;
/// Shift of the rotation format code within the flags.
pub const FLAGS_ROTATION_SHIFT: u16 = 8;

/// The float layout of every frame of a session: which groups, which rotation format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FrameLayout {
    /// The selected channel groups.
    pub channels: ChannelSet,
    /// Encoding of joint rotations (`body`, `hands`).
    pub rotation: RotationFormat,
}

impl FrameLayout {
    /// A layout of `channels` with rotations encoded as `rotation`.
    pub const fn new(channels: ChannelSet, rotation: RotationFormat) -> Self {
        FrameLayout { channels, rotation }
    }

    /// Floats per frame.
    pub fn floats_per_frame(&self) -> usize {
        self.channels.groups().map(|g| g.len(self.rotation)).sum()
    }

    /// Float range of `group` within a frame, if selected.
    pub fn range(&self, group: ChannelGroup) -> Option<Range<usize>> {
        let mut offset = 0;
        for g in self.channels.groups() {
            let len = g.len(self.rotation);
            if g == group {
                return Some(offset..offset + len);
            }
            offset += len;
        }
        None
    }

    /// The 16-bit flags of the binary header: group bits 0–6, rotation code in bits 8–9.
    pub fn flags(&self) -> u16 {
        self.channels.bits() | (self.rotation.code() << FLAGS_ROTATION_SHIFT)
    }

    /// The layout encoded by binary header flags.
    ///
    /// Fails with [`ProtocolError::BadFrameFlags`] if reserved bits are set or no group
    /// is selected.
    pub fn from_flags(flags: u16) -> Result<Self, ProtocolError> {
        if flags & !(FLAGS_GROUP_MASK | FLAGS_ROTATION_MASK) != 0 {
            return Err(ProtocolError::BadFrameFlags { flags });
        }
        let channels = ChannelSet::from_bits(flags & FLAGS_GROUP_MASK);
        if channels.is_empty() {
            return Err(ProtocolError::BadFrameFlags { flags });
        }
        let rotation =
            RotationFormat::from_code((flags & FLAGS_ROTATION_MASK) >> FLAGS_ROTATION_SHIFT)
                .ok_or(ProtocolError::BadFrameFlags { flags })?;
        Ok(FrameLayout { channels, rotation })
    }

    /// Appends the selected content of `frame` to `out`, in wire order, encoding joint
    /// rotations with [`FrameLayout::rotation`]. Appends exactly
    /// [`FrameLayout::floats_per_frame`] floats.
    pub fn encode_frame(&self, frame: &MotionFrame, out: &mut Vec<f32>) {
        for group in self.channels.groups() {
            match group {
                ChannelGroup::Body => {
                    for aa in &frame.pose[..NUM_BODY_JOINTS] {
                        self.rotation.encode_into(*aa, out);
                    }
                }
                ChannelGroup::Hands => {
                    for aa in &frame.pose[NUM_BODY_JOINTS..] {
                        self.rotation.encode_into(*aa, out);
                    }
                }
                ChannelGroup::Face => out.extend_from_slice(&frame.expression),
                ChannelGroup::Trans => out.extend_from_slice(&frame.trans),
                ChannelGroup::Contacts => out.extend_from_slice(&frame.contacts),
                ChannelGroup::JointPositions => {
                    for p in &frame.joint_positions {
                        out.extend_from_slice(p);
                    }
                }
                ChannelGroup::Vrm => crate::vrm::encode_vrm(frame, out),
            }
        }
    }
}

/// Consecutive output frames `first .. first + count` with their time codes.
///
/// Invariants (checked by every constructor and decoder): at least one frame, at most
/// `u32::MAX`; one time code per frame, strictly increasing; exactly
/// `count × floats_per_frame` values, all finite; at least one channel group.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameBatch {
    first: u64,
    layout: FrameLayout,
    time_codes: Vec<u64>,
    values: Vec<f32>,
}

impl FrameBatch {
    /// Builds a batch from explicit time codes and frame-major `values`.
    pub fn new(
        first: u64,
        layout: FrameLayout,
        time_codes: Vec<u64>,
        values: Vec<f32>,
    ) -> Result<Self, ProtocolError> {
        let count = time_codes.len();
        if count == 0 {
            return Err(ProtocolError::EmptyBatch);
        }
        if u32::try_from(count).is_err() {
            return Err(ProtocolError::BatchTooLarge { count });
        }
        if first.checked_add(count as u64).is_none() {
            return Err(ProtocolError::BadFrames {
                field: "first".into(),
                reason: "first + count overflows".into(),
            });
        }
        if layout.channels.is_empty() {
            return Err(ProtocolError::BadFrameFlags {
                flags: layout.flags(),
            });
        }
        let fpf = layout.floats_per_frame();
        let expected = count
            .checked_mul(fpf)
            .ok_or(ProtocolError::BatchTooLarge { count })?;
        if values.len() != expected {
            return Err(ProtocolError::FrameShapeMismatch {
                field: "values".into(),
                expected,
                found: values.len(),
            });
        }
        if let Some(index) = (1..count).find(|&i| time_codes[i] <= time_codes[i - 1]) {
            return Err(ProtocolError::TimeCodesNotIncreasing { index });
        }
        if let Some(pos) = values.iter().position(|v| !v.is_finite()) {
            return Err(ProtocolError::NonFiniteFrameValue {
                frame: pos / fpf,
                offset: pos % fpf,
            });
        }
        Ok(FrameBatch {
            first,
            layout,
            time_codes,
            values,
        })
    }

    /// Builds a batch whose time codes follow the frame clock at `sample_rate`
    /// (`time_code(i) = floor(i × sample_rate / 30)`); `values` must hold a whole number
    /// of frames.
    pub fn from_clock(
        first: u64,
        layout: FrameLayout,
        sample_rate: u32,
        values: Vec<f32>,
    ) -> Result<Self, ProtocolError> {
        let fpf = layout.floats_per_frame();
        if fpf == 0 {
            return Err(ProtocolError::BadFrameFlags {
                flags: layout.flags(),
            });
        }
        if !values.len().is_multiple_of(fpf) {
            return Err(ProtocolError::FrameShapeMismatch {
                field: "values".into(),
                expected: values.len().div_ceil(fpf) * fpf,
                found: values.len(),
            });
        }
        let count = values.len() / fpf;
        let time_codes = (0..count as u64)
            .map(|i| time_code(first.saturating_add(i), sample_rate))
            .collect();
        FrameBatch::new(first, layout, time_codes, values)
    }

    /// Encodes `frames` with `layout` (see [`FrameLayout::encode_frame`]) into a batch on
    /// the frame clock at `sample_rate`.
    pub fn from_motion(
        first: u64,
        layout: FrameLayout,
        sample_rate: u32,
        frames: &[MotionFrame],
    ) -> Result<Self, ProtocolError> {
        let mut values = Vec::with_capacity(frames.len() * layout.floats_per_frame());
        for frame in frames {
            layout.encode_frame(frame, &mut values);
        }
        FrameBatch::from_clock(first, layout, sample_rate, values)
    }

    /// Index of the first frame.
    pub fn first(&self) -> u64 {
        self.first
    }

    /// Number of frames (≥ 1).
    pub fn count(&self) -> usize {
        self.time_codes.len()
    }

    /// Frame indices covered: `first .. first + count`.
    pub fn indices(&self) -> Range<u64> {
        self.first..self.first + self.count() as u64
    }

    /// The layout of every frame.
    pub fn layout(&self) -> FrameLayout {
        self.layout
    }

    /// Time codes (input sample index) of each frame.
    pub fn time_codes(&self) -> &[u64] {
        &self.time_codes
    }

    /// All values, frame-major.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// The floats of frame `i` of the batch (0-based within the batch).
    pub fn frame(&self, i: usize) -> Option<&[f32]> {
        let fpf = self.layout.floats_per_frame();
        self.values
            .get(i.checked_mul(fpf)?..i.checked_add(1)?.checked_mul(fpf)?)
    }

    /// The floats of `group` in frame `i` of the batch, if the group is selected.
    pub fn group(&self, i: usize, group: ChannelGroup) -> Option<&[f32]> {
        let range = self.layout.range(group)?;
        self.frame(i)?.get(range)
    }

    /// Consumes the batch, returning its time codes and values.
    pub fn into_parts(self) -> (Vec<u64>, Vec<f32>) {
        (self.time_codes, self.values)
    }

    /// Size of the binary encoding in bytes: `24 + 8 × count + 4 × count × floats_per_frame`.
    pub fn binary_len(&self) -> usize {
        FRAME_HEADER_LEN + 8 * self.count() + 4 * self.values.len()
    }

    /// The binary encoding (see the module docs and `docs/PROTOCOL.md`):
    ///
    /// | offset | size | type    | field                        |
    /// |--------|------|---------|------------------------------|
    /// | 0      | 4    | `[u8]`  | magic `MTF1`                 |
    /// | 4      | 2    | `u16`   | format version (1)           |
    /// | 6      | 2    | `u16`   | flags                        |
    /// | 8      | 8    | `u64`   | first frame index            |
    /// | 16     | 4    | `u32`   | count                        |
    /// | 20     | 4    | `u32`   | floats per frame `F`         |
    /// | 24     | 8·count | `u64[]` | time codes                 |
    /// | 24+8·count | 4·count·F | `f32[]` | values, frame-major |
    ///
    /// All integers and floats are little-endian.
    pub fn to_binary(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.binary_len());
        self.write_binary(&mut out);
        out
    }

    /// Appends the binary encoding to `out`.
    pub fn write_binary(&self, out: &mut Vec<u8>) {
        out.reserve(self.binary_len());
        out.extend_from_slice(&FRAME_MAGIC);
        out.extend_from_slice(&FRAME_FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&self.layout.flags().to_le_bytes());
        out.extend_from_slice(&self.first.to_le_bytes());
        // Both fit: `new` bounds the count by u32::MAX and fpf is at most 995.
        out.extend_from_slice(&(self.count() as u32).to_le_bytes());
        out.extend_from_slice(&(self.layout.floats_per_frame() as u32).to_le_bytes());
        for t in &self.time_codes {
            out.extend_from_slice(&t.to_le_bytes());
        }
        for v in &self.values {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }

    /// Decodes a binary frame batch, validating every header field and the invariants.
    pub fn from_binary(bytes: &[u8]) -> Result<Self, ProtocolError> {
        if let Some(magic) = bytes.get(..4)
            && magic != FRAME_MAGIC
        {
            return Err(ProtocolError::BadMagic {
                found: [magic[0], magic[1], magic[2], magic[3]],
            });
        }
        if bytes.len() < FRAME_HEADER_LEN {
            return Err(ProtocolError::TruncatedFrames {
                needed: FRAME_HEADER_LEN,
                found: bytes.len(),
            });
        }
        let u16_at = |o: usize| u16::from_le_bytes([bytes[o], bytes[o + 1]]);
        let u32_at =
            |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
        let version = u16_at(4);
        if version != FRAME_FORMAT_VERSION {
            return Err(ProtocolError::UnsupportedFrameVersion { found: version });
        }
        let layout = FrameLayout::from_flags(u16_at(6))?;
        let mut first = [0u8; 8];
        first.copy_from_slice(&bytes[8..16]);
        let first = u64::from_le_bytes(first);
        let count = u32_at(16) as usize;
        let fpf = u32_at(20) as usize;
        let expected_fpf = layout.floats_per_frame();
        if fpf != expected_fpf {
            return Err(ProtocolError::FloatsPerFrameMismatch {
                expected: expected_fpf,
                found: fpf,
            });
        }
        if count == 0 {
            return Err(ProtocolError::EmptyBatch);
        }
        // count < 2^32 and fpf ≤ 995, so this cannot overflow a 64-bit usize; checked
        // anyway for 32-bit targets.
        let needed = count
            .checked_mul(8 + 4 * fpf)
            .and_then(|body| body.checked_add(FRAME_HEADER_LEN))
            .ok_or(ProtocolError::BatchTooLarge { count })?;
        if bytes.len() < needed {
            return Err(ProtocolError::TruncatedFrames {
                needed,
                found: bytes.len(),
            });
        }
        if bytes.len() > needed {
            return Err(ProtocolError::TrailingBytes {
                expected: needed,
                found: bytes.len(),
            });
        }
        let values_at = FRAME_HEADER_LEN + 8 * count;
        let time_codes = bytes[FRAME_HEADER_LEN..values_at]
            .chunks_exact(8)
            .map(|b| u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
            .collect();
        let values = bytes[values_at..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        FrameBatch::new(first, layout, time_codes, values)
    }
}

mod json;
pub(crate) use json::FramesJson;
