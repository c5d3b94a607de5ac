//! How dtpipe shows the sha256 digests it records (input files, manifests, shards, data) in
//! tables, refusals and summaries: the first 12 hex digits, enough to tell files apart by eye.

/// The short form of a hex digest: its first 12 characters, or all of it when it is shorter
/// (or not plain hex), so that a malformed record is shown rather than a panic.
pub fn short_hash(sha256: &str) -> &str {
    sha256.get(..12).unwrap_or(sha256)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_hash_keeps_twelve_digits_and_never_panics() {
        let sha = "3883b366c94c0f5e9d2a1b7c8e6f4a3d2c1b0a99887766554433221100ffeedd";
        assert_eq!(short_hash(sha), "3883b366c94c");
        assert_eq!(short_hash("abc"), "abc");
        assert_eq!(short_hash(""), "");
        // 11 ASCII bytes then a two-byte char across the cut: shown whole, not sliced.
        assert_eq!(short_hash("0123456789aé"), "0123456789aé");
    }
}
