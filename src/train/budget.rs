//! The image cache's memory budget (`--cache-budget`): plain Rust, so the CLI parses the flag in
//! every build.

use anyhow::{Context, Result};

use super::config::Size;

/// Bytes the cache would take: every image as RGB u8 at network size.
pub fn cache_bytes(images: usize, size: Size) -> u64 {
    images as u64 * size.width as u64 * size.height as u64 * 3
}

/// The default budget: half the memory available now (Linux `MemAvailable`), or 4 GiB where that
/// cannot be read.
pub fn default_budget() -> u64 {
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
        let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib * 1024)
    });
    available.map_or(4 << 30, |b| b / 2)
}

/// A byte count in the unit that shows its size: B below 1 KB, then KB, MB, GB or TB (powers of
/// 1024, as `parse_bytes` reads them), with one decimal below 10 of the unit and none above.
pub fn show_bytes(bytes: u64) -> String {
    const UNITS: [&str; 4] = ["KB", "MB", "GB", "TB"];
    if bytes < 1024 {
        return format!("{bytes} B");
    }
    let mut value = bytes as f64 / 1024.0;
    let mut unit = 0;
    while value >= 1023.95 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    if value < 9.95 {
        format!("{value:.1} {}", UNITS[unit])
    } else {
        format!("{value:.0} {}", UNITS[unit])
    }
}

/// Parses a byte count: plain bytes or a number with K, M, G or T (powers of 1024, an optional
/// trailing B or iB), e.g. `2G`, `512M`, `1.5GiB`.
pub fn parse_bytes(text: &str) -> Result<u64> {
    let t = text.trim();
    let upper = t.to_ascii_uppercase();
    let stripped = upper
        .strip_suffix("IB")
        .or_else(|| upper.strip_suffix('B'))
        .unwrap_or(&upper);
    let (number, shift) = match stripped.chars().last() {
        Some('K') => (&stripped[..stripped.len() - 1], 10),
        Some('M') => (&stripped[..stripped.len() - 1], 20),
        Some('G') => (&stripped[..stripped.len() - 1], 30),
        Some('T') => (&stripped[..stripped.len() - 1], 40),
        _ => (stripped, 0),
    };
    let value: f64 = number
        .trim()
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite() && *v >= 0.0)
        .with_context(|| {
            format!("not a size: {text:?} (give bytes, or a number with K, M, G or T: 2G, 512M)")
        })?;
    Ok((value * (1u64 << shift) as f64) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_show_in_the_unit_of_their_size() {
        let cases = [
            (0, "0 B"),
            (1023, "1023 B"),
            (1024, "1.0 KB"),
            (27_648, "27 KB"),
            (1_048_575, "1.0 MB"),
            (5 << 20, "5.0 MB"),
            (11_150 << 20, "11 GB"),
            (3 << 40, "3.0 TB"),
            (4096 << 40, "4096 TB"),
        ];
        for (bytes, shown) in cases {
            assert_eq!(show_bytes(bytes), shown, "{bytes}");
        }
        // What it shows, `--cache-budget` reads back.
        assert_eq!(parse_bytes("27KB").unwrap(), 27 << 10);
    }

    #[test]
    fn sizes_parse_with_binary_units_and_reject_nonsense() {
        assert_eq!(parse_bytes("2G").unwrap(), 2 << 30);
        assert_eq!(parse_bytes("512M").unwrap(), 512 << 20);
        assert_eq!(parse_bytes("512mb").unwrap(), 512 << 20);
        assert_eq!(parse_bytes("1.5GiB").unwrap(), 3 << 29);
        assert_eq!(parse_bytes("4096").unwrap(), 4096);
        assert_eq!(parse_bytes("0").unwrap(), 0);
        for bad in ["", "G", "two", "-1G", "1X"] {
            let e = parse_bytes(bad).unwrap_err().to_string();
            assert!(e.contains("not a size"), "{bad}: {e}");
        }
    }

    #[test]
    fn the_cache_estimate_is_rgb_at_network_size() {
        let size = Size {
            height: 240,
            width: 424,
        };
        // 305 KB per image, as the issue counts.
        assert_eq!(cache_bytes(1, size), 305_280);
        assert_eq!(cache_bytes(16_558, size), 16_558 * 305_280);
        assert!(default_budget() > 0);
    }
}
