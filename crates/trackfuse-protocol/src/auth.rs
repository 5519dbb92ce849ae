//! The shared key of the authenticated UDP stream (`output.auth_key_file`,
//! `trackfuse listen --auth-key-file`; docs/udp-output.md, "Authenticated
//! telegrams") and its MAC: HMAC-SHA-256 (RFC 2104) truncated to its first
//! 128 bits, as RFC 4868 truncates it for IPsec.
//!
//! HMAC-SHA-256 rather than BLAKE3 because every controller's language has
//! it in its standard library (Python's `hmac`, Go's `crypto/hmac`, Java's
//! `javax.crypto.Mac`, .NET's `HMACSHA256`), and because the project
//! already builds `ring` (for TLS to the MQTT broker), whose HMAC is used
//! here: no new crate. 128 bits of tag leave a forger one chance in 2^128
//! per datagram, far beyond what a UDP flood can try.
//!
//! Pure: the key comes in as text (the file is read by `config`), the MAC
//! is computed on the caller's bytes, nothing allocates (the HMAC states
//! of the key are precomputed once by [`AuthKey`]).

use ring::hmac;

/// Bytes of key material: as long as SHA-256's output (RFC 2104's
/// recommended minimum is the output length).
pub const KEY_LEN: usize = 32;

/// Bytes of the truncated MAC carried in each authenticated datagram.
pub const MAC_LEN: usize = 16;

/// One truncated MAC.
pub type Mac = [u8; MAC_LEN];

/// A 256-bit key shared by the daemon and its controllers, with ring's
/// precomputed HMAC states. `Debug` does not show it.
#[derive(Clone)]
pub struct AuthKey {
    bytes: [u8; KEY_LEN],
    hmac: hmac::Key,
}

impl AuthKey {
    pub fn new(bytes: [u8; KEY_LEN]) -> Self {
        Self {
            bytes,
            hmac: hmac::Key::new(hmac::HMAC_SHA256, &bytes),
        }
    }

    /// The key of a key file's text: 64 hexadecimal digits (either case),
    /// white space around them allowed (a trailing newline), nothing else.
    /// What `openssl rand -hex 32` writes. An all-zero key is refused: it
    /// is a placeholder, not a secret.
    pub fn from_hex_text(text: &str) -> Result<Self, String> {
        let digits = text.trim();
        if digits.len() != 2 * KEY_LEN {
            return Err(format!(
                "expected {} hexadecimal digits (a {KEY_LEN}-byte key, as `openssl rand -hex {KEY_LEN}` writes), found {} characters",
                2 * KEY_LEN,
                digits.chars().count()
            ));
        }
        let mut bytes = [0u8; KEY_LEN];
        for (i, pair) in digits.as_bytes().chunks(2).enumerate() {
            let nibble = |c: u8| (c as char).to_digit(16);
            match (nibble(pair[0]), nibble(pair[1])) {
                (Some(hi), Some(lo)) => bytes[i] = (hi * 16 + lo) as u8,
                _ => {
                    return Err(format!(
                        "character {} is not a hexadecimal digit; expected {} of them and nothing else",
                        2 * i + 1 + usize::from(nibble(pair[0]).is_some()),
                        2 * KEY_LEN
                    ));
                }
            }
        }
        if bytes.iter().all(|&b| b == 0) {
            return Err("the key is all zeros; write a random one (`openssl rand -hex 32`)".into());
        }
        Ok(Self::new(bytes))
    }

    /// The truncated MAC of `data`.
    pub fn mac(&self, data: &[u8]) -> Mac {
        let tag = hmac::sign(&self.hmac, data);
        let mut mac = [0u8; MAC_LEN];
        mac.copy_from_slice(&tag.as_ref()[..MAC_LEN]);
        mac
    }

    /// Whether `mac` is the truncated MAC of `data`, compared without an
    /// early exit (the time taken tells a forger nothing about how many
    /// leading bytes were right).
    pub fn verify(&self, data: &[u8], mac: &[u8]) -> bool {
        let expected = self.mac(data);
        mac.len() == MAC_LEN
            && expected
                .iter()
                .zip(mac)
                .fold(0u8, |acc, (a, b)| acc | (a ^ b))
                == 0
    }
}

impl PartialEq for AuthKey {
    fn eq(&self, other: &Self) -> bool {
        self.bytes == other.bytes
    }
}

impl Eq for AuthKey {}

impl std::fmt::Debug for AuthKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("AuthKey(..)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// RFC 4231 test case 2 ("Jefe"), and the RFC 4868 truncation: the
    /// first 16 bytes of its HMAC-SHA-256. The key of a case is not 32
    /// bytes, so ring's key is built directly.
    #[test]
    fn hmac_sha256_128_of_rfc_4231() {
        let key = hmac::Key::new(hmac::HMAC_SHA256, b"Jefe");
        let tag = hmac::sign(&key, b"what do ya want for nothing?");
        assert_eq!(
            tag.as_ref(),
            hex("5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843").as_slice()
        );
        // Test case 1 with a 32-byte key made of its 20 bytes and zeros is
        // the same key to HMAC (keys are zero-padded to the block).
        let mut k = [0u8; KEY_LEN];
        k[..20].copy_from_slice(&[0x0b; 20]);
        let ours = AuthKey::new(k).mac(b"Hi There");
        assert_eq!(
            ours.as_slice(),
            &hex("b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7")[..16]
        );
    }

    #[test]
    fn key_text() {
        let text = "000102030405060708090a0b0c0d0e0f101112131415161718191A1B1C1D1E1F\n";
        let k = AuthKey::from_hex_text(text).unwrap();
        let expected: [u8; 32] = std::array::from_fn(|i| i as u8);
        assert_eq!(k, AuthKey::new(expected));
        assert_eq!(format!("{k:?}"), "AuthKey(..)");
        for (bad, why) in [
            ("", "found 0 characters"),
            ("00", "found 2 characters"),
            (&"0".repeat(64), "all zeros"),
            (&format!("{}g", &text[..63]), "character 64 is not"),
            (&format!("x{}", &text[1..64]), "character 1 is not"),
            (&format!("{} {}", &text[..32], &text[32..64]), "found 65"),
            (&"é".repeat(32), "character 1 is not"),
        ] {
            let e = AuthKey::from_hex_text(bad).unwrap_err();
            assert!(e.contains(why), "{bad:?}: {e}");
        }
    }

    #[test]
    fn verify_is_exact() {
        let k = AuthKey::new([7; 32]);
        let mac = k.mac(b"telegram");
        assert!(k.verify(b"telegram", &mac));
        assert!(!k.verify(b"telegrae", &mac));
        assert!(!AuthKey::new([8; 32]).verify(b"telegram", &mac));
        for i in 0..MAC_LEN {
            let mut m = mac;
            m[i] ^= 0x80;
            assert!(!k.verify(b"telegram", &m));
        }
        assert!(!k.verify(b"telegram", &mac[..15]));
    }
}
