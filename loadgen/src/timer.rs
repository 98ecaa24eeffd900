//! A sub-millisecond sleep inside the async runtime (Linux): a `timerfd` armed at an absolute
//! CLOCK_MONOTONIC time and watched by the runtime's own event loop.
//!
//! The tokio timer rounds every sleep up to the next millisecond, which would add up to a
//! millisecond to every open-loop latency. A separate sleeping thread is precise but costs a
//! second thread wake-up per request (that thread, then the runtime); under CPU contention
//! each wake-up waits for a core. The timerfd wakes the runtime thread directly, once.
//! Elsewhere the tokio timer is used (millisecond resolution; the report names the timer).

#[cfg(not(target_os = "linux"))]
pub use fallback::{KIND, Timer};
#[cfg(target_os = "linux")]
pub use timerfd::{KIND, Timer};

#[cfg(not(target_os = "linux"))]
mod fallback {
    use std::{io, time::Instant};

    /// The timer in use, for the report.
    pub const KIND: &str = "tokio";

    /// The tokio timer (rounds up to the millisecond).
    pub struct Timer;

    impl Timer {
        /// A timer.
        pub fn new() -> io::Result<Timer> {
            Ok(Timer)
        }

        /// Sleeps until `t` (rounded up to the millisecond).
        pub async fn sleep_until(&self, t: Instant) -> io::Result<()> {
            tokio::time::sleep_until(tokio::time::Instant::from_std(t)).await;
            Ok(())
        }
    }
}

#[cfg(target_os = "linux")]
mod timerfd {
    use std::{
        io,
        os::fd::{AsRawFd, FromRawFd, OwnedFd},
        time::Instant,
    };

    use tokio::io::{Interest, unix::AsyncFd};

    /// The timer in use, for the report.
    pub const KIND: &str = "timerfd";

    /// A one-shot precise timer.
    pub struct Timer {
        /// The timerfd, registered with the runtime.
        fd: AsyncFd<OwnedFd>,
        /// An `Instant` and the CLOCK_MONOTONIC reading taken with it (std's `Instant` is
        /// CLOCK_MONOTONIC on Linux, but does not expose its value).
        base: (Instant, libc::timespec),
    }

    fn monotonic_now() -> io::Result<libc::timespec> {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes one timespec to the pointer, which is valid and ours.
        if unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) } != 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(ts)
    }

    impl Timer {
        /// A timer on the current runtime (must be called inside it).
        pub fn new() -> io::Result<Timer> {
            // SAFETY: timerfd_create takes no pointers; a non-negative result is a new fd that
            // nothing else owns.
            let raw = unsafe {
                libc::timerfd_create(
                    libc::CLOCK_MONOTONIC,
                    libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
                )
            };
            if raw < 0 {
                return Err(io::Error::last_os_error());
            }
            // SAFETY: `raw` is a valid fd owned by nobody else (just created).
            let owned = unsafe { OwnedFd::from_raw_fd(raw) };
            let base = (Instant::now(), monotonic_now()?);
            // SAFETY: the fd is owned by the `OwnedFd` the `AsyncFd` holds, so it stays open and
            // the same for the `AsyncFd`'s whole life.
            let fd = unsafe { AsyncFd::register_with_interest(owned, Interest::READABLE) }?;
            Ok(Timer { fd, base })
        }

        /// The CLOCK_MONOTONIC time of `t`.
        fn timespec_of(&self, t: Instant) -> libc::timespec {
            let (base_instant, base_ts) = self.base;
            let ahead = t.saturating_duration_since(base_instant);
            let nanos = base_ts.tv_nsec as u64 + u64::from(ahead.subsec_nanos());
            libc::timespec {
                tv_sec: base_ts.tv_sec
                    + ahead.as_secs() as libc::time_t
                    + (nanos / 1_000_000_000) as libc::time_t,
                tv_nsec: (nanos % 1_000_000_000) as libc::c_long,
            }
        }

        /// Sleeps until `t` (returns at once when `t` has passed).
        pub async fn sleep_until(&self, t: Instant) -> io::Result<()> {
            if t <= Instant::now() {
                return Ok(());
            }
            let spec = libc::itimerspec {
                it_interval: libc::timespec {
                    tv_sec: 0,
                    tv_nsec: 0,
                },
                it_value: self.timespec_of(t),
            };
            let fd = self.fd.get_ref().as_raw_fd();
            // SAFETY: `spec` is a valid itimerspec; the old value is not asked for (null).
            let armed = unsafe {
                libc::timerfd_settime(fd, libc::TFD_TIMER_ABSTIME, &spec, std::ptr::null_mut())
            };
            if armed != 0 {
                return Err(io::Error::last_os_error());
            }
            loop {
                let mut ready = self.fd.readable().await?;
                let mut expirations = [0u8; 8];
                // SAFETY: reads at most 8 bytes into an 8-byte buffer we own.
                let n =
                    unsafe { libc::read(fd, expirations.as_mut_ptr().cast(), expirations.len()) };
                if n == 8 {
                    return Ok(());
                }
                let e = io::Error::last_os_error();
                if e.kind() == io::ErrorKind::WouldBlock {
                    ready.clear_ready();
                    continue;
                }
                return Err(e);
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use std::time::Duration;

        #[tokio::test(flavor = "current_thread")]
        async fn sleeps_precisely_and_never_early() {
            let timer = Timer::new().unwrap();
            let mut late = Vec::new();
            for _ in 0..20 {
                let due = Instant::now() + Duration::from_micros(300);
                timer.sleep_until(due).await.unwrap();
                let now = Instant::now();
                assert!(now >= due, "woke early");
                late.push(now - due);
            }
            late.sort();
            // Far below the millisecond a tokio sleep would round to (generous: CI is shared).
            assert!(
                late[10] < Duration::from_micros(900),
                "median lateness {:?}",
                late[10]
            );
            // A time in the past returns at once.
            timer.sleep_until(Instant::now()).await.unwrap();
        }
    }
}
