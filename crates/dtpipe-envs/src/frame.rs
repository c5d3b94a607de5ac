//! Length-prefixed frames: a 4-byte little-endian payload length, then the payload.

use std::io::{self, Read, Write};

/// The largest payload either side accepts (the worker's `MAX_FRAME_BYTES`).
pub const MAX_FRAME_BYTES: usize = 64 * 1024 * 1024;

/// What reading one frame gave.
#[derive(Debug)]
pub(crate) enum Frame {
    Payload(Vec<u8>),
    /// Clean end of stream between frames.
    Eof,
    /// The stream is not frames (bad length, cut inside a frame); it cannot be re-synchronised.
    Garbage(String),
}

pub(crate) fn write_frame(w: &mut impl Write, payload: &[u8]) -> io::Result<()> {
    let len = u32::try_from(payload.len())
        .ok()
        .filter(|&n| n as usize <= MAX_FRAME_BYTES)
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "frame too large"))?;
    let mut buf = Vec::with_capacity(4 + payload.len());
    buf.extend_from_slice(&len.to_le_bytes());
    buf.extend_from_slice(payload);
    w.write_all(&buf)?;
    w.flush()
}

/// Reads until `buf` is full; returns how many bytes were read before EOF.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

pub(crate) fn read_frame(r: &mut impl Read) -> Frame {
    let mut header = [0u8; 4];
    match read_full(r, &mut header) {
        Ok(0) => return Frame::Eof,
        Ok(4) => {}
        Ok(n) => {
            return Frame::Garbage(format!(
                "stream ended inside a frame header ({n} of 4 bytes)"
            ));
        }
        Err(e) => return Frame::Garbage(format!("cannot read a frame header: {e}")),
    }
    let len = u32::from_le_bytes(header) as usize;
    if len > MAX_FRAME_BYTES {
        return Frame::Garbage(format!(
            "frame header declares {len} bytes (over the {MAX_FRAME_BYTES}-byte limit; \
             the header bytes were {:?}, not a frame)",
            String::from_utf8_lossy(&header)
        ));
    }
    let mut payload = vec![0u8; len];
    match read_full(r, &mut payload) {
        Ok(n) if n == len => Frame::Payload(payload),
        Ok(n) => Frame::Garbage(format!("stream ended inside a frame ({n} of {len} bytes)")),
        Err(e) => Frame::Garbage(format!("cannot read a frame: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_bad_streams_are_garbage() {
        let mut buf = Vec::new();
        write_frame(&mut buf, b"{\"ok\":true}").unwrap();
        write_frame(&mut buf, b"").unwrap();
        let mut r = buf.as_slice();
        assert!(matches!(read_frame(&mut r), Frame::Payload(p) if p == b"{\"ok\":true}"));
        assert!(matches!(read_frame(&mut r), Frame::Payload(p) if p.is_empty()));
        assert!(matches!(read_frame(&mut r), Frame::Eof));
        // Text where a header should be declares an absurd length.
        assert!(matches!(
            read_frame(&mut &b"hello world"[..]),
            Frame::Garbage(_)
        ));
        assert!(matches!(
            read_frame(&mut &b"\x05\x00"[..]),
            Frame::Garbage(_)
        ));
        assert!(matches!(
            read_frame(&mut &b"\x05\x00\x00\x00abc"[..]),
            Frame::Garbage(_)
        ));
    }
}
