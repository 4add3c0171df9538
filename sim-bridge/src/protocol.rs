//! Encoding and decoding of the messages defined in `sim-bridge/PROTOCOL.md`.
//!
//! Pure functions over byte slices: no I/O, no iceoryx2, so every layout is unit-tested here.
//! The layout itself is specified only in PROTOCOL.md; keep the two in step.

use crate::spec::{ActionSpace, EnvSpec, ObsDtype, ObsSpace};

/// The bytes `A N S B` read as a little-endian u32.
pub const MAGIC: [u8; 4] = *b"ANSB";
/// Protocol version spoken by this crate.
pub const VERSION: u16 = 2;
/// Size of the fixed header in bytes.
pub const HEADER_LEN: usize = 24;

/// Request ops. A successful reply carries `op | REPLY_BIT`; a failed one [`OP_ERROR`].
pub const OP_SPEC: u16 = 1;
pub const OP_RESET: u16 = 2;
pub const OP_STEP: u16 = 3;
pub const OP_CLOSE: u16 = 4;
pub const OP_STEP_SOME: u16 = 5;
pub const REPLY_BIT: u16 = 0x80;
pub const OP_ERROR: u16 = 0xFF;

/// Human-readable name of an op, for error messages.
pub fn op_name(op: u16) -> &'static str {
    match op & !REPLY_BIT {
        OP_SPEC => "SPEC",
        OP_RESET => "RESET",
        OP_STEP => "STEP",
        OP_CLOSE => "CLOSE",
        OP_STEP_SOME => "STEP_SOME",
        0x7F => "ERROR",
        _ => "UNKNOWN",
    }
}

/// ERROR code: the env raised an exception; the batch is half done (PROTOCOL.md).
pub const ERR_ENV_EXCEPTION: u32 = 7;

/// Name of an ERROR reply code (PROTOCOL.md, "ERROR reply").
pub fn error_code_name(code: u32) -> &'static str {
    match code {
        1 => "malformed message",
        2 => "protocol version mismatch",
        3 => "unknown op",
        4 => "bad action",
        5 => "non-finite action",
        6 => "discrete action out of range",
        7 => "env raised an exception",
        8 => "bad reset request",
        9 => "step before reset",
        _ => "unknown error code",
    }
}

/// The fixed 24-byte header of every message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub version: u16,
    pub op: u16,
    pub seq: u32,
    pub count: u32,
    pub body_len: u32,
}

/// A message that does not follow PROTOCOL.md.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct DecodeError(pub String);

fn derr<T>(msg: impl Into<String>) -> Result<T, DecodeError> {
    Err(DecodeError(msg.into()))
}

/// Rounds `n` up to a multiple of 8.
#[inline]
pub fn pad8(n: usize) -> usize {
    (n + 7) & !7
}

impl Header {
    pub fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&self.version.to_le_bytes());
        out.extend_from_slice(&self.op.to_le_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.extend_from_slice(&self.count.to_le_bytes());
        out.extend_from_slice(&self.body_len.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
    }

    /// Parses and checks the header of `msg`: magic, version and that the body length matches.
    pub fn parse(msg: &[u8]) -> Result<Header, DecodeError> {
        if msg.len() < HEADER_LEN {
            return derr(format!(
                "message of {} bytes is shorter than the {HEADER_LEN}-byte header",
                msg.len()
            ));
        }
        if msg[0..4] != MAGIC {
            return derr(format!("bad magic {:02x?}, expected \"ANSB\"", &msg[0..4]));
        }
        let h = Header {
            version: u16_at(msg, 4),
            op: u16_at(msg, 6),
            seq: u32_at(msg, 8),
            count: u32_at(msg, 12),
            body_len: u32_at(msg, 16),
        };
        if h.version != VERSION {
            return derr(format!(
                "protocol version mismatch: the peer speaks version {}, this side speaks {VERSION}",
                h.version
            ));
        }
        if h.body_len as usize != msg.len() - HEADER_LEN {
            return derr(format!(
                "body_len {} does not match the {} bytes after the header",
                h.body_len,
                msg.len() - HEADER_LEN
            ));
        }
        Ok(h)
    }
}

#[inline]
fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
#[inline]
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

/// Builds a request: header plus body, with `body_len` filled in at the end.
pub struct RequestWriter<'a> {
    buf: &'a mut Vec<u8>,
}

impl<'a> RequestWriter<'a> {
    pub fn new(buf: &'a mut Vec<u8>, op: u16, seq: u32, count: u32) -> Self {
        buf.clear();
        Header {
            version: VERSION,
            op,
            seq,
            count,
            body_len: 0,
        }
        .write(buf);
        RequestWriter { buf }
    }
    pub fn align8(&mut self) {
        let n = pad8(self.buf.len());
        self.buf.resize(n, 0);
    }
    pub fn u32s(&mut self, v: impl IntoIterator<Item = u32>) {
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub fn u8s(&mut self, v: impl IntoIterator<Item = u8>) {
        self.buf.extend(v);
    }
    pub fn u64s(&mut self, v: impl IntoIterator<Item = u64>) {
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub fn f32s(&mut self, v: &[f32]) {
        self.buf.reserve(v.len() * 4);
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub fn i64s(&mut self, v: &[i64]) {
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    /// Writes the final body length into the header.
    pub fn finish(self) {
        let body = (self.buf.len() - HEADER_LEN) as u32;
        self.buf[16..20].copy_from_slice(&body.to_le_bytes());
    }
}

/// Encodes a request with an empty body (SPEC, CLOSE).
pub fn encode_empty(buf: &mut Vec<u8>, op: u16, seq: u32) {
    RequestWriter::new(buf, op, seq, 0).finish();
}

/// Encodes a RESET request for local env indices with optional seeds.
pub fn encode_reset(buf: &mut Vec<u8>, seq: u32, items: &[(u32, Option<u64>)]) {
    let mut w = RequestWriter::new(buf, OP_RESET, seq, items.len() as u32);
    w.u32s(items.iter().map(|(i, _)| *i));
    w.align8();
    w.u8s(items.iter().map(|(_, s)| s.is_some() as u8));
    w.align8();
    w.u64s(items.iter().map(|(_, s)| s.unwrap_or(0)));
    w.finish();
}

/// The actions of one STEP request.
#[derive(Debug, Clone, Copy)]
pub enum ActionsRef<'a> {
    /// Box action space: `num_envs × act_len` values, env-major.
    Box(&'a [f32]),
    /// Discrete action space: one value per env.
    Discrete(&'a [i64]),
}

/// Encodes a STEP request for `count` envs.
pub fn encode_step(buf: &mut Vec<u8>, seq: u32, count: u32, actions: ActionsRef<'_>) {
    let mut w = RequestWriter::new(buf, OP_STEP, seq, count);
    match actions {
        ActionsRef::Box(a) => w.f32s(a),
        ActionsRef::Discrete(a) => w.i64s(a),
    }
    w.finish();
}

/// Encodes a STEP_SOME request for `count` envs: the actions, then the `active` mask (held
/// envs are not stepped; their actions are still sent, and must still be valid).
pub fn encode_step_some(
    buf: &mut Vec<u8>,
    seq: u32,
    count: u32,
    actions: ActionsRef<'_>,
    active: &[bool],
) {
    let mut w = RequestWriter::new(buf, OP_STEP_SOME, seq, count);
    match actions {
        ActionsRef::Box(a) => w.f32s(a),
        ActionsRef::Discrete(a) => w.i64s(a),
    }
    w.align8();
    w.u8s(active.iter().map(|&a| a as u8));
    w.finish();
}

/// A cursor over a message body that follows the pad8 rule.
pub struct Reader<'a> {
    msg: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// Starts reading right after the header.
    pub fn body(msg: &'a [u8]) -> Self {
        Reader {
            msg,
            pos: HEADER_LEN,
        }
    }
    pub fn align8(&mut self) {
        self.pos = pad8(self.pos);
    }
    pub fn bytes(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.msg.len());
        match end {
            Some(end) => {
                let s = &self.msg[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => derr(format!(
                "message truncated: needed {n} bytes at offset {}, message has {}",
                self.pos,
                self.msg.len()
            )),
        }
    }
    pub fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.bytes(1)?[0])
    }
    pub fn u16(&mut self) -> Result<u16, DecodeError> {
        Ok(u16_at(self.bytes(2)?, 0))
    }
    pub fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32_at(self.bytes(4)?, 0))
    }
    pub fn i32(&mut self) -> Result<i32, DecodeError> {
        Ok(self.u32()? as i32)
    }
    pub fn i64(&mut self) -> Result<i64, DecodeError> {
        Ok(i64::from_le_bytes(self.bytes(8)?.try_into().unwrap()))
    }
    pub fn u32s(&mut self, n: usize) -> Result<Vec<u32>, DecodeError> {
        Ok(self
            .bytes(n * 4)?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    pub fn f64s(&mut self, n: usize) -> Result<Vec<f64>, DecodeError> {
        let mut v = vec![0.0; n];
        self.f64s_into(&mut v)?;
        Ok(v)
    }
    pub fn f64s_into(&mut self, out: &mut [f64]) -> Result<(), DecodeError> {
        let b = self.bytes(out.len() * 8)?;
        for (o, c) in out.iter_mut().zip(b.chunks_exact(8)) {
            *o = f64::from_le_bytes(c.try_into().unwrap());
        }
        Ok(())
    }
    /// Reads `out.len()` observation values of `dtype` into `out` (f32 or u8 destination).
    pub fn obs_into(&mut self, dtype: ObsDtype, out: ObsSliceMut<'_>) -> Result<(), DecodeError> {
        match (dtype, out) {
            (ObsDtype::F32, ObsSliceMut::F32(o)) => {
                let b = self.bytes(o.len() * 4)?;
                for (x, c) in o.iter_mut().zip(b.chunks_exact(4)) {
                    *x = f32::from_le_bytes(c.try_into().unwrap());
                }
                Ok(())
            }
            (ObsDtype::U8, ObsSliceMut::U8(o)) => {
                o.copy_from_slice(self.bytes(o.len())?);
                Ok(())
            }
            _ => derr("observation dtype does not match the destination buffer"),
        }
    }
    pub fn bools_into(&mut self, out: &mut [bool]) -> Result<(), DecodeError> {
        let b = self.bytes(out.len())?;
        for (o, &x) in out.iter_mut().zip(b) {
            *o = match x {
                0 => false,
                1 => true,
                v => return derr(format!("flag byte {v} is neither 0 nor 1")),
            };
        }
        Ok(())
    }
    pub fn string(&mut self) -> Result<String, DecodeError> {
        let n = self.u32()? as usize;
        let b = self.bytes(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| DecodeError("string is not UTF-8".into()))
    }
    pub fn finished(&self) -> Result<(), DecodeError> {
        if self.pos == self.msg.len() {
            Ok(())
        } else {
            derr(format!(
                "{} unexpected trailing bytes after the body",
                self.msg.len() - self.pos
            ))
        }
    }
}

/// A mutable view of observation storage in either dtype.
pub enum ObsSliceMut<'a> {
    F32(&'a mut [f32]),
    U8(&'a mut [u8]),
}

/// Decodes the body of an ERROR reply into (code, message).
pub fn decode_error(msg: &[u8]) -> Result<(u32, String), DecodeError> {
    let mut r = Reader::body(msg);
    let code = r.u32()?;
    let n = r.u32()? as usize;
    let text = String::from_utf8_lossy(r.bytes(n)?).into_owned();
    Ok((code, text))
}

fn read_shape(r: &mut Reader<'_>) -> Result<Vec<usize>, DecodeError> {
    let ndim = r.u8()? as usize;
    let _reserved = r.u16()?;
    Ok(r.u32s(ndim)?.into_iter().map(|d| d as usize).collect())
}

/// Decodes a SPEC reply.
pub fn decode_spec(msg: &[u8]) -> Result<EnvSpec, DecodeError> {
    let mut r = Reader::body(msg);
    let num_envs = r.u32()? as usize;
    let max_steps = r.i32()?;
    let obs_dtype = match r.u8()? {
        1 => ObsDtype::F32,
        2 => ObsDtype::U8,
        d => return derr(format!("unknown observation dtype code {d}")),
    };
    let obs_shape = read_shape(&mut r)?;
    let obs_len: usize = obs_shape.iter().product();
    r.align8();
    let obs_low = r.f64s(obs_len)?;
    let obs_high = r.f64s(obs_len)?;
    let kind = r.u8()?;
    let act_shape = read_shape(&mut r)?;
    r.align8();
    let action = match kind {
        1 => {
            let n: usize = act_shape.iter().product();
            ActionSpace::Box {
                low: r.f64s(n)?,
                high: r.f64s(n)?,
                shape: act_shape,
            }
        }
        2 => ActionSpace::Discrete {
            n: r.i64()?,
            start: r.i64()?,
        },
        k => return derr(format!("unknown action kind code {k}")),
    };
    let env_id = r.string()?;
    let info = r.string()?;
    r.finished()?;
    Ok(EnvSpec {
        env_id,
        num_envs,
        max_episode_steps: (max_steps >= 0).then_some(max_steps as u32),
        obs: ObsSpace {
            dtype: obs_dtype,
            shape: obs_shape,
            low: obs_low,
            high: obs_high,
        },
        action,
        info,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trip_and_checks() {
        let mut buf = Vec::new();
        let mut w = RequestWriter::new(&mut buf, OP_STEP, 7, 2);
        w.f32s(&[1.0, 2.0]);
        w.finish();
        let h = Header::parse(&buf).unwrap();
        assert_eq!(
            h,
            Header {
                version: VERSION,
                op: OP_STEP,
                seq: 7,
                count: 2,
                body_len: 8
            }
        );
        let mut bad = buf.clone();
        bad[0] = b'X';
        assert!(Header::parse(&bad).unwrap_err().0.contains("magic"));
        let mut bad = buf.clone();
        bad[4] = 9;
        assert!(Header::parse(&bad).unwrap_err().0.contains("version 9"));
        assert!(Header::parse(&buf[..buf.len() - 1])
            .unwrap_err()
            .0
            .contains("body_len"));
        assert!(Header::parse(&buf[..10]).unwrap_err().0.contains("shorter"));
    }

    #[test]
    fn step_some_layout_is_padded() {
        let mut buf = Vec::new();
        encode_step_some(
            &mut buf,
            3,
            3,
            ActionsRef::Box(&[1.0, 2.0, 3.0]),
            &[true, false, true],
        );
        // header 24, actions 12 -> 36, pad to 40, mask 3 -> 43
        assert_eq!(buf.len(), 43);
        let h = Header::parse(&buf).unwrap();
        assert_eq!((h.op, h.count, h.body_len), (OP_STEP_SOME, 3, 19));
        assert_eq!(&buf[36..40], &[0; 4]);
        assert_eq!(&buf[40..43], &[1, 0, 1]);
    }

    #[test]
    fn reset_layout_is_padded() {
        let mut buf = Vec::new();
        encode_reset(&mut buf, 1, &[(0, Some(5)), (3, None), (1, Some(u64::MAX))]);
        // header 24, idx 12 -> 36, pad to 40, flags 3 -> 43, pad to 48, seeds 24 -> 72
        assert_eq!(buf.len(), 72);
        assert_eq!(u32_at(&buf, 24 + 4), 3);
        assert_eq!(&buf[40..43], &[1, 0, 1]);
        assert_eq!(&buf[43..48], &[0; 5]);
        assert_eq!(
            u64::from_le_bytes(buf[64..72].try_into().unwrap()),
            u64::MAX
        );
        assert_eq!(Header::parse(&buf).unwrap().body_len, 48);
    }

    fn spec_bytes() -> Vec<u8> {
        // A spec reply written by hand, following PROTOCOL.md.
        let mut b = Vec::new();
        Header {
            version: VERSION,
            op: OP_SPEC | REPLY_BIT,
            seq: 0,
            count: 0,
            body_len: 0,
        }
        .write(&mut b);
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&1000i32.to_le_bytes());
        b.extend_from_slice(&[1, 1, 0, 0]);
        b.extend_from_slice(&3u32.to_le_bytes()); // shape [3], now at 40
        for v in [f64::NEG_INFINITY, -1.0, 0.0, f64::INFINITY, 1.0, 2.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&[2, 0, 0, 0]); // discrete, ndim 0
        b.resize(pad8(b.len()), 0);
        b.extend_from_slice(&6i64.to_le_bytes());
        b.extend_from_slice(&0i64.to_le_bytes());
        b.extend_from_slice(&4u32.to_le_bytes());
        b.extend_from_slice(b"Foo0");
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(b"{}");
        let body = (b.len() - HEADER_LEN) as u32;
        b[16..20].copy_from_slice(&body.to_le_bytes());
        b
    }

    #[test]
    fn spec_decodes() {
        let s = decode_spec(&spec_bytes()).unwrap();
        assert_eq!(s.num_envs, 2);
        assert_eq!(s.max_episode_steps, Some(1000));
        assert_eq!(s.obs.shape, vec![3]);
        assert_eq!(s.obs.low, vec![f64::NEG_INFINITY, -1.0, 0.0]);
        assert_eq!(s.obs.high[0], f64::INFINITY);
        assert_eq!(s.action, ActionSpace::Discrete { n: 6, start: 0 });
        assert_eq!(s.env_id, "Foo0");
    }

    #[test]
    fn spec_rejects_trailing_and_truncated() {
        let mut b = spec_bytes();
        b.push(0);
        let body = (b.len() - HEADER_LEN) as u32;
        b[16..20].copy_from_slice(&body.to_le_bytes());
        assert!(decode_spec(&b).unwrap_err().0.contains("trailing"));
        let mut b = spec_bytes();
        b.truncate(60);
        assert!(decode_spec(&b).unwrap_err().0.contains("truncated"));
    }

    #[test]
    fn flags_must_be_bool() {
        let mut b = vec![0u8; HEADER_LEN];
        b.extend_from_slice(&[0, 1, 2]);
        let mut out = [false; 3];
        assert!(Reader::body(&b).bools_into(&mut out).is_err());
    }
}
