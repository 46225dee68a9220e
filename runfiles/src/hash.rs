//! Content hashes: FNV-1a (the `fnv` crate), the one hash of the project.

use std::hash::Hasher;

/// FNV-1a (64 bit) of `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h = fnv::FnvHasher::default();
    h.write(bytes);
    h.finish()
}

/// The hash of a resolved configuration text, as stored in checkpoints (16 hex digits).
pub fn config_hash(toml: &str) -> String {
    format!("{:016x}", fnv1a(toml.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_reference_values() {
        // The published FNV-1a 64 test vectors.
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a(b"foobar"), 0x8594_4171_f739_67e8);
        assert_eq!(config_hash("foobar"), "85944171f73967e8");
    }
}
