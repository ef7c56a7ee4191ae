//! Time stamps of flight logs: ISO 8601 / DJI / EXIF date-times to epoch seconds, without a
//! date library (the formats are few and fixed).

/// Days from 1970-01-01 to a proleptic Gregorian date (Howard Hinnant's civil algorithm).
fn days_from_civil(year: i64, month: u32, day: u32) -> i64 {
    let y = if month <= 2 { year - 1 } else { year };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let m = month as i64;
    let doy = (153 * (if m > 2 { m - 3 } else { m + 9 }) + 2) / 5 + day as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

fn number<T: std::str::FromStr>(text: &str) -> Option<T> {
    if text.is_empty() || !text.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    text.parse().ok()
}

/// Parses `YYYY-MM-DD[T ]HH:MM:SS[.fff][Z|+hh:mm|-hh:mm]`, also with `:`, `/` or `.` as the
/// date separator (EXIF, DJI logs, Phantom SRT tracks' `2017.08.05`) and `,` as the decimal
/// mark. Older DJI firmwares split the fraction once more, milliseconds then microseconds
/// (`01:22:35,118,697` is 35.118697 s). Without a zone, UTC.
pub fn parse_datetime(text: &str) -> Option<f64> {
    let text = text.trim();
    let (date, rest) = text.split_at_checked(10)?;
    let sep = date.as_bytes().get(4).copied()?;
    if !matches!(sep, b'-' | b':' | b'/' | b'.') || date.as_bytes().get(7).copied() != Some(sep) {
        return None;
    }
    let year: i64 = number(&date[0..4])?;
    let month: u32 = number(&date[5..7])?;
    let day: u32 = number(&date[8..10])?;
    if !(1..=12).contains(&month) || !(1..=31).contains(&day) {
        return None;
    }
    let rest = rest.strip_prefix(['T', 't', ' '])?;
    let (clock, zone_s) = split_zone(rest)?;
    let mut parts = clock.splitn(3, ':');
    let hour: u32 = number(parts.next()?)?;
    let minute: u32 = number(parts.next()?)?;
    let seconds_text = parts.next()?;
    let (whole, fraction) = seconds_text.split_once(['.', ',']).unwrap_or((seconds_text, ""));
    // `118,697`: milliseconds, then microseconds, each three digits.
    let fraction = match fraction.split_once(',') {
        Some((millis, micros)) if millis.len() == 3 && micros.len() == 3 => format!("{millis}{micros}"),
        Some(_) => return None,
        None => fraction.to_string(),
    };
    let second: u32 = number(whole)?;
    let fraction: f64 =
        if fraction.is_empty() { 0.0 } else { number::<u64>(&fraction)? as f64 / 10f64.powi(fraction.len() as i32) };
    if hour > 23 || minute > 59 || second > 60 {
        return None;
    }
    let days = days_from_civil(year, month, day);
    Some((days * 86_400 + (hour * 3600 + minute * 60 + second) as i64) as f64 + fraction - zone_s)
}

/// Whether a date-time [`parse_datetime`] reads states its zone (`Z`, `+hh:mm`, `-hhmm`).
pub fn states_zone(text: &str) -> bool {
    let text = text.trim();
    let Some(clock) = text.get(11..) else { return false };
    clock.ends_with(['Z', 'z']) || clock.contains(['+', '-'])
}

/// Splits a trailing zone (`Z`, `+hh:mm`, `-hhmm`) off a clock; returns the offset in seconds.
fn split_zone(clock: &str) -> Option<(&str, f64)> {
    if let Some(stripped) = clock.strip_suffix(['Z', 'z']) {
        return Some((stripped, 0.0));
    }
    if let Some(position) = clock.rfind(['+', '-']) {
        let (body, zone) = clock.split_at(position);
        let sign = if zone.starts_with('-') { -1.0 } else { 1.0 };
        let digits: String = zone[1..].chars().filter(|c| *c != ':').collect();
        if digits.len() != 4 {
            return None;
        }
        let hours: f64 = number::<u32>(&digits[0..2])? as f64;
        let minutes: f64 = number::<u32>(&digits[2..4])? as f64;
        return Some((body, sign * (hours * 3600.0 + minutes * 60.0)));
    }
    Some((clock, 0.0))
}

/// Parses the date and clock of a DJI flight record converted to CSV: `m/d/Y` (`1/31/2024`)
/// and a 12-hour clock with hundredths (`2:05:03.25 PM`), or a 24-hour one; a clock without a
/// zone, read as UTC like [`parse_datetime`].
pub fn parse_month_day_year_clock(date: &str, clock: &str) -> Option<f64> {
    let mut parts = date.trim().splitn(3, '/');
    let month: u32 = number(parts.next()?)?;
    let day: u32 = number(parts.next()?)?;
    let year: i64 = number(parts.next()?)?;
    if !(1..=12).contains(&month) || !(1..=31).contains(&day) || year < 1000 {
        return None;
    }
    let clock = clock.trim();
    let (clock, meridiem) = match clock.rsplit_once(' ') {
        Some((c, m)) if m.eq_ignore_ascii_case("am") => (c.trim(), Some(false)),
        Some((c, m)) if m.eq_ignore_ascii_case("pm") => (c.trim(), Some(true)),
        _ => (clock, None),
    };
    let mut fields = clock.splitn(3, ':');
    let hour: u32 = number(fields.next()?)?;
    let minute: u32 = number(fields.next()?)?;
    let seconds_text = fields.next()?;
    let (whole, fraction) = seconds_text.split_once('.').unwrap_or((seconds_text, ""));
    let second: u32 = number(whole)?;
    let fraction: f64 =
        if fraction.is_empty() { 0.0 } else { number::<u64>(fraction)? as f64 / 10f64.powi(fraction.len() as i32) };
    let hour = match meridiem {
        Some(pm) if (1..=12).contains(&hour) => hour % 12 + if pm { 12 } else { 0 },
        Some(_) => return None,
        None => hour,
    };
    if hour > 23 || minute > 59 || second > 60 {
        return None;
    }
    let days = days_from_civil(year, month, day);
    Some((days * 86_400 + (hour * 3600 + minute * 60 + second) as i64) as f64 + fraction)
}

/// Parses an SRT cue time `HH:MM:SS,mmm` to seconds.
pub fn parse_cue_time(text: &str) -> Option<f64> {
    let text = text.trim().replace('.', ",");
    let (clock, millis) = text.split_once(',').unwrap_or((&text, "0"));
    let mut parts = clock.splitn(3, ':');
    let hours: u64 = number(parts.next()?)?;
    let minutes: u64 = number(parts.next()?)?;
    let seconds: u64 = number(parts.next()?)?;
    let millis: u64 = number(millis)?;
    Some((hours * 3600 + minutes * 60 + seconds) as f64 + millis as f64 / 1e3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn date_times_in_the_formats_logs_use() {
        assert_eq!(parse_datetime("1970-01-01T00:00:00Z"), Some(0.0));
        assert_eq!(parse_datetime("2000-03-01 00:00:00"), Some(951_868_800.0));
        assert_eq!(parse_datetime("2023:05:01 12:00:00"), Some(1_682_942_400.0));
        assert_eq!(parse_datetime("2023-05-01T14:00:00+02:00"), Some(1_682_942_400.0));
        let t = parse_datetime("2023-05-01 12:00:00,250").unwrap();
        assert!((t - 1_682_942_400.25).abs() < 1e-6);
        // Phantom tracks' dotted date; older firmwares' milliseconds,microseconds.
        assert_eq!(parse_datetime("2017.08.05 14:11:51"), Some(1_501_942_311.0));
        let t = parse_datetime("2019-09-25 01:22:35,118,697").unwrap();
        assert!((t - 1_569_374_555.118_697).abs() < 1e-6, "{t}");
        for bad in [
            "",
            "2023-13-01 00:00:00",
            "2023-05-01",
            "yesterday",
            "2023-05-01 25:00:00",
            "2023-05-01 12:00:00+2",
            "2023.05-01 12:00:00",
            "2019-09-25 01:22:35,118,69",
            "2019-09-25 01:22:35,11,697",
        ] {
            assert_eq!(parse_datetime(bad), None, "{bad}");
        }
        // DJI flight records: m/d/Y and a 12-hour clock with hundredths.
        assert_eq!(parse_month_day_year_clock("5/1/2023", "12:00:00.00 PM"), Some(1_682_942_400.0));
        assert_eq!(parse_month_day_year_clock("5/1/2023", "12:00:00 AM"), Some(1_682_899_200.0));
        let t = parse_month_day_year_clock("05/01/2023", "2:05:03.25 PM").unwrap();
        assert!((t - (1_682_942_400.0 + 7503.25)).abs() < 1e-6, "{t}");
        assert_eq!(parse_month_day_year_clock("5/1/2023", "14:05:03"), Some(1_682_942_400.0 + 7503.0));
        for (date, clock) in
            [("13/1/2023", "1:00:00 PM"), ("5/1/2023", "13:00:00 PM"), ("5/1", "1:00:00"), ("5/1/2023", "0:00:00 AM")]
        {
            assert_eq!(parse_month_day_year_clock(date, clock), None, "{date} {clock}");
        }
        assert!(states_zone("2024-01-01T10:00:00Z") && states_zone("2024-01-01 10:00:00-05:00"));
        assert!(!states_zone("2024-01-01 10:00:00") && !states_zone("2024-01-01"));
        assert_eq!(parse_cue_time("00:01:02,500"), Some(62.5));
        assert_eq!(parse_cue_time("1:2"), None);
    }
}
