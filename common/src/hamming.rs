//! Hamming single-error-correcting codes for the block labels of the fixed block
//! scan (Section 3.1 of the paper): each block's id is spelt out one bit per
//! projector frame, and a camera pixel that misreads one of those bits still
//! recovers the id.
//!
//! Classic layout: code positions 1..=n, parity bits at the powers of two, data
//! bits elsewhere. Pure functions; never panics for any input word.

/// A Hamming code carrying `data_bits` bits of label.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HammingCode {
    pub data_bits: u32,
    pub parity_bits: u32,
}

impl HammingCode {
    /// The shortest Hamming code that carries `data_bits` (1..=26) bits.
    pub fn for_data_bits(data_bits: u32) -> Self {
        assert!((1..=26).contains(&data_bits), "label of {data_bits} bits");
        let mut r = 2;
        while (1u32 << r) < data_bits + r + 1 {
            r += 1;
        }
        HammingCode {
            data_bits,
            parity_bits: r,
        }
    }

    /// The code for labels `0..count`.
    pub fn for_labels(count: u64) -> Self {
        let bits = (64 - count.saturating_sub(1).leading_zeros()).max(1);
        Self::for_data_bits(bits)
    }

    /// Bits per code word, i.e. projector frames per label.
    pub fn code_bits(&self) -> u32 {
        self.data_bits + self.parity_bits
    }

    /// Code word for `data`; bit `i` of the result is code position `i + 1`.
    pub fn encode(&self, data: u32) -> u32 {
        let n = self.code_bits();
        let mut word = 0u32;
        let mut d = 0;
        for pos in 1..=n {
            if !pos.is_power_of_two() {
                if (data >> d) & 1 == 1 {
                    word |= 1 << (pos - 1);
                }
                d += 1;
            }
        }
        let syndrome = self.syndrome(word);
        for i in 0..self.parity_bits {
            if (syndrome >> i) & 1 == 1 {
                word |= 1 << ((1u32 << i) - 1);
            }
        }
        word
    }

    fn syndrome(&self, word: u32) -> u32 {
        let mut s = 0;
        for pos in 1..=self.code_bits() {
            if (word >> (pos - 1)) & 1 == 1 {
                s ^= pos;
            }
        }
        s
    }

    /// Decodes a received word: `(data, corrected_bit_position)`. A single flipped
    /// bit is corrected; the position is 1-based, `None` if the word was clean.
    pub fn decode(&self, word: u32) -> (u32, Option<u32>) {
        let n = self.code_bits();
        let word = word & ((1u64 << n) - 1) as u32;
        let s = self.syndrome(word);
        let (fixed, pos) = if s != 0 && s <= n {
            (word ^ (1 << (s - 1)), Some(s))
        } else {
            (word, None)
        };
        let mut data = 0u32;
        let mut d = 0;
        for pos in 1..=n {
            if !pos.is_power_of_two() {
                if (fixed >> (pos - 1)) & 1 == 1 {
                    data |= 1 << d;
                }
                d += 1;
            }
        }
        (data, pos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_single_bit_error_is_corrected() {
        for bits in [1, 4, 11, 14] {
            let code = HammingCode::for_data_bits(bits);
            let limit = 1u32 << bits;
            for data in (0..limit).step_by((limit as usize / 97).max(1)) {
                let word = code.encode(data);
                assert_eq!(code.decode(word), (data, None));
                for flip in 0..code.code_bits() {
                    let (got, pos) = code.decode(word ^ (1 << flip));
                    assert_eq!(got, data, "data {data}, flipped bit {flip}");
                    assert_eq!(pos, Some(flip + 1));
                }
            }
        }
    }

    #[test]
    fn code_lengths_match_hamming_bounds() {
        assert_eq!(HammingCode::for_data_bits(4).code_bits(), 7);
        assert_eq!(HammingCode::for_data_bits(11).code_bits(), 15);
        assert_eq!(HammingCode::for_labels(12288).data_bits, 14);
        assert_eq!(HammingCode::for_labels(1).data_bits, 1);
    }
}
