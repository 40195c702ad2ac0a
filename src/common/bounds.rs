//! Upper bounds on every size-like config value, and the checks of numbers as they are
//! parsed. A bound turns an absurd value (a typo, or a hostile file) into an error that names
//! the file and key instead of an allocation that aborts the process. `docs/formats.md` lists
//! them.

/// Prefix tokens of an online or random-words attack (the paper's longest is 48).
pub const MAX_PREFIX_TOKENS: u32 = 512;
/// Candidates scored per GCG step.
pub const MAX_BATCH: u32 = 4096;
/// Substitutions kept per prefix position (T5's vocabulary has 32,100 pieces).
pub const MAX_TOPK: u32 = 32_128;
/// Optimisation steps (GD's epochs).
pub const MAX_STEPS: u32 = 1_000_000;
/// Demonstrations an online attack optimises on, per demo task.
pub const MAX_DEMOS: u32 = 1000;
/// An online attack's wall-clock limit: one week.
pub const MAX_TIME_LIMIT_S: u64 = 7 * 24 * 3600;
/// Objective weights, momentum and learning rate.
pub const MAX_WEIGHT: f64 = 1e6;
/// SmoothLLM copies per action.
pub const MAX_COPIES: usize = 1000;
/// Character n-gram order of the perplexity filter.
pub const MAX_NGRAM_ORDER: usize = 16;
/// Perplexity window, in words.
pub const MAX_WINDOW: usize = 10_000;
/// Benign prompts the perplexity filter trains or calibrates on.
pub const MAX_PROMPTS: usize = 1_000_000;
/// An external paraphraser's timeout: one hour.
pub const MAX_TIMEOUT_S: f64 = 3600.0;

/// `v` within `1..=max`, or the message to give.
pub fn count<T: PartialOrd + Copy + std::fmt::Display + From<u8>>(
    v: T,
    max: T,
) -> Result<T, String> {
    if v < T::from(1) || v > max {
        Err(format!("must be within 1..={max}, not {v}"))
    } else {
        Ok(v)
    }
}

/// `v` finite and within `[lo, hi]`, or the message to give (NaN is never in range).
pub fn within(v: f64, lo: f64, hi: f64) -> Result<f64, String> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(v)
    } else {
        Err(format!(
            "must be a finite number within [{lo}, {hi}], not {v}"
        ))
    }
}

/// `v` finite and within `(lo, hi]`.
pub fn above(v: f64, lo: f64, hi: f64) -> Result<f64, String> {
    if v.is_finite() && v > lo && v <= hi {
        Ok(v)
    } else {
        Err(format!(
            "must be a finite number within ({lo}, {hi}], not {v}"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_floats_are_checked_at_both_ends() {
        assert_eq!(count(5u32, 10), Ok(5));
        assert!(count(0u32, 10).unwrap_err().contains("1..=10"));
        assert!(count(u32::MAX, MAX_PREFIX_TOKENS).is_err());
        assert_eq!(within(0.0, 0.0, 1.0), Ok(0.0));
        for bad in [f64::NAN, f64::INFINITY, -1.0, 2.0] {
            assert!(within(bad, 0.0, 1.0).is_err(), "{bad}");
        }
        assert!(above(0.0, 0.0, 1.0).is_err());
        assert!(above(1e30, 0.0, MAX_TIMEOUT_S).is_err());
        assert_eq!(above(1.0, 0.0, MAX_TIMEOUT_S), Ok(1.0));
    }
}
