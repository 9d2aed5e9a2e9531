//! Real-time settings of the daemon's threads: CPU pinning, `SCHED_FIFO` priority, a 1 ns
//! timer slack, locking all memory, and the absolute-deadline sleep of the control tick.
//!
//! Each setting is a system call that an unprivileged process may be refused
//! (`EPERM` without `CAP_SYS_NICE` / `CAP_IPC_LOCK` or an `rtprio`/`memlock` limit): the
//! caller decides whether a refusal stops the daemon (`rt_strict`) or is logged.

/// A refused or invalid real-time setting.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The CPU index is not one this process may run on.
    #[error("CPU {cpu} is not available to this process ({available} CPUs): {source}")]
    BadCpu {
        /// Requested CPU.
        cpu: usize,
        /// CPUs the system reports online.
        available: usize,
        /// The OS error.
        source: std::io::Error,
    },
    /// `SCHED_FIFO` priority outside 1..=99.
    #[error("SCHED_FIFO priority {0} is outside 1..=99")]
    BadPriority(i32),
    /// The kernel refused the call (usually missing privileges or limits).
    #[error("{what} refused: {source}")]
    Refused {
        /// What was asked for.
        what: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
}

fn online_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Pins the calling thread to CPU `cpu`.
pub fn pin_current_thread(cpu: usize) -> Result<(), RtError> {
    pin_current_thread_to(&[cpu])
}

/// Restricts the calling thread (and the threads it creates afterwards, such as the
/// policy's pool workers) to the CPUs in `cpus`.
pub fn pin_current_thread_to(cpus: &[usize]) -> Result<(), RtError> {
    // SAFETY: cpu_set_t is plain data; CPU_SET only indexes inside it (checked below).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &cpu in cpus {
            if cpu >= 8 * std::mem::size_of::<libc::cpu_set_t>() {
                return Err(RtError::BadCpu {
                    cpu,
                    available: online_cpus(),
                    source: std::io::Error::from_raw_os_error(libc::EINVAL),
                });
            }
            libc::CPU_SET(cpu, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(RtError::BadCpu {
                cpu: cpus.first().copied().unwrap_or(0),
                available: online_cpus(),
                source: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(())
}

/// Sets the calling thread's nice value (−20..=19; threads it creates afterwards inherit
/// it). A negative value lets the policy's threads win the CPU from normal processes.
pub fn set_nice(nice: i32) -> Result<(), RtError> {
    // SAFETY: gettid has no arguments; setpriority takes plain integers.
    let r = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, nice)
    };
    if r != 0 {
        return Err(RtError::Refused {
            what: "setpriority (nice)",
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

/// Puts the calling thread in `SCHED_FIFO` at `priority` (1..=99).
pub fn set_fifo_priority(priority: i32) -> Result<(), RtError> {
    if !(1..=99).contains(&priority) {
        return Err(RtError::BadPriority(priority));
    }
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: one sched_param read by the kernel; pid 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(RtError::Refused {
            what: "SCHED_FIFO",
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

/// The calling thread's scheduling policy (`libc::SCHED_OTHER`, `libc::SCHED_FIFO`, …).
pub fn current_policy() -> i32 {
    // SAFETY: no arguments beyond the calling thread's id.
    unsafe { libc::sched_getscheduler(0) }
}

/// Sets the calling thread's timer slack to 1 ns, so sleeps of a normal-priority thread
/// are not rounded up by the default 50 µs (real-time threads have no slack anyway).
pub fn tight_timer_slack() -> Result<(), RtError> {
    // SAFETY: PR_SET_TIMERSLACK takes one integer.
    if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) } != 0 {
        return Err(RtError::Refused {
            what: "PR_SET_TIMERSLACK",
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

/// Locks every page the process has mapped and will map (weights, arena, shared memory,
/// stacks), so no page fault stalls a loop.
pub fn lock_all_memory() -> Result<(), RtError> {
    // SAFETY: flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(RtError::Refused {
            what: "mlockall",
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

/// Sleeps until `deadline_ns` on `CLOCK_MONOTONIC` (an absolute deadline, so the time the
/// tick itself took does not shift the next one); returns at once if it has passed.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: one timespec read; a signal interrupting the sleep (EINTR) is retried.
    unsafe {
        while libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        ) == libc::EINTR
        {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_apply_or_are_refused_cleanly() {
        // On a thread of its own: the test harness's threads keep their settings.
        std::thread::spawn(|| {
            pin_current_thread(0).unwrap();
            assert!(matches!(
                pin_current_thread(100_000),
                Err(RtError::BadCpu { .. })
            ));
            assert!(matches!(set_fifo_priority(0), Err(RtError::BadPriority(0))));
            match set_fifo_priority(10) {
                Ok(()) => assert_eq!(current_policy(), libc::SCHED_FIFO),
                Err(RtError::Refused { .. }) => assert_eq!(current_policy(), libc::SCHED_OTHER),
                Err(e) => panic!("{e}"),
            }
            pin_current_thread_to(&[0]).unwrap();
            match set_nice(-5) {
                Ok(()) => {
                    // SAFETY: reads the calling thread's nice value.
                    let tid = unsafe { libc::syscall(libc::SYS_gettid) } as libc::id_t;
                    assert_eq!(unsafe { libc::getpriority(libc::PRIO_PROCESS, tid) }, -5);
                }
                Err(RtError::Refused { .. }) => {}
                Err(e) => panic!("{e}"),
            }
            tight_timer_slack().unwrap();
            let t = m2tok_client::monotonic_ns();
            sleep_until_ns(t + 2_000_000);
            assert!(m2tok_client::monotonic_ns() >= t + 2_000_000);
            sleep_until_ns(t); // in the past: returns at once
        })
        .join()
        .unwrap();
    }
}
