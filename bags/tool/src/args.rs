//! Value parsers of the `lkmrl-bag` command line (clap `value_parser`s):
//! numbers a user types are refused with a clear message (clap exits with
//! code 2) unless they make sense, so no NaN, infinity, negative or
//! absurdly large value reaches a `Duration` or an allocation.

use std::time::Duration;

/// Longest time argument accepted, in seconds (~31.7 years).
pub const MAX_SECONDS: f64 = 1e9;

/// Most COLA draws per update `--cola-draws` accepts (the policy node's
/// default is 200).
pub const MAX_COLA_DRAWS: u64 = 1_000_000;

fn number(text: &str) -> Result<f64, String> {
    text.trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a number"))
}

/// A time in seconds: a number from 0 to [`MAX_SECONDS`].
pub fn seconds(text: &str) -> Result<Duration, String> {
    let v = number(text)?;
    if !(0.0..=MAX_SECONDS).contains(&v) {
        return Err(format!(
            "must be a number of seconds from 0 to {MAX_SECONDS:e}, got {text}"
        ));
    }
    Duration::try_from_secs_f64(v).map_err(|e| format!("{text}: {e}"))
}

/// A finite number (no NaN, no infinity).
pub fn finite(text: &str) -> Result<f64, String> {
    let v = number(text)?;
    if !v.is_finite() {
        return Err(format!("must be a finite number, got {text}"));
    }
    Ok(v)
}

/// A playback rate: a finite number >= 0.
pub fn rate(text: &str) -> Result<f64, String> {
    let v = finite(text)?;
    if v < 0.0 {
        return Err(format!("must be >= 0, got {text}"));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_numbers_are_refused() {
        assert_eq!(seconds("2.5").unwrap(), Duration::from_millis(2500));
        assert_eq!(seconds("0").unwrap(), Duration::ZERO);
        for bad in ["inf", "-inf", "NaN", "-1", "1e10", "1e300"] {
            assert_eq!(
                seconds(bad).unwrap_err(),
                format!("must be a number of seconds from 0 to 1e9, got {bad}")
            );
        }
        for bad in ["", "x", "1,5"] {
            assert_eq!(
                seconds(bad).unwrap_err(),
                format!("{bad:?} is not a number")
            );
        }
        assert_eq!(rate("0").unwrap(), 0.0);
        assert_eq!(rate(" 2.5 ").unwrap(), 2.5);
        for bad in ["inf", "NaN"] {
            assert_eq!(
                rate(bad).unwrap_err(),
                format!("must be a finite number, got {bad}")
            );
        }
        assert_eq!(rate("-0.5").unwrap_err(), "must be >= 0, got -0.5");
        assert_eq!(finite("-3").unwrap(), -3.0);
        assert_eq!(
            finite("nan").unwrap_err(),
            "must be a finite number, got nan"
        );
    }
}
