//! Wall-clock and GPS time of a monotonic capture stamp.

/// Seconds from the UNIX epoch to the GPS epoch (1980-01-06 00:00:00 UTC).
const GPS_EPOCH_UNIX_S: u64 = 315_964_800;
/// GPS time is ahead of UTC by the leap seconds since 1980: 18 since 2017-01-01
/// (IERS Bulletin C: none added since).
const GPS_LEAP_SECONDS: u64 = 18;
/// Seconds in a GPS week.
const WEEK_S: u64 = 604_800;

fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec and both clocks exist on Linux.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// UNIX time (ns) of the monotonic instant `monotonic_ns` (the pipeline's
/// stamps are CLOCK_MONOTONIC): now's wall clock less the time since then.
pub fn unix_ns_of(monotonic_ns: u64) -> u64 {
    let mono = clock_ns(libc::CLOCK_MONOTONIC);
    let wall = clock_ns(libc::CLOCK_REALTIME);
    wall.saturating_sub(mono.saturating_sub(monotonic_ns))
}

/// `(week, milliseconds into the week)` of GPS time at UNIX time `unix_ns`.
pub fn gps_week(unix_ns: u64) -> (u16, u32) {
    let gps_ms =
        (unix_ns / 1_000_000).saturating_sub(GPS_EPOCH_UNIX_S * 1000) + GPS_LEAP_SECONDS * 1000;
    let week = gps_ms / (WEEK_S * 1000);
    let ms = gps_ms % (WEEK_S * 1000);
    (week as u16, ms as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gps_week_of_known_dates() {
        // 2017-01-01 00:00:00 UTC is GPS week 1930, day 0 (a Sunday): 18 leap seconds in.
        let unix_ns = 1_483_228_800u64 * 1_000_000_000;
        assert_eq!(gps_week(unix_ns), (1930, 18_000));
        // The GPS epoch itself.
        assert_eq!(gps_week(GPS_EPOCH_UNIX_S * 1_000_000_000), (0, 18_000));
    }

    #[test]
    fn unix_time_of_a_monotonic_stamp_is_now_less_its_age() {
        let mono = clock_ns(libc::CLOCK_MONOTONIC);
        let wall = clock_ns(libc::CLOCK_REALTIME);
        let then = unix_ns_of(mono - 2_000_000_000);
        // Two seconds before now, give or take the microseconds between the reads.
        let age = wall as i64 - then as i64;
        assert!((age - 2_000_000_000).abs() < 10_000_000, "age {age} ns");
    }
}
