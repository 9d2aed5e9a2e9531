//! The Piper driver against a fake Piper on the other end of a Unix `SOCK_SEQPACKET`
//! socketpair (16-byte `can_frame` records, as a CAN socket carries them; this machine's
//! kernel has no vcan). The fake decodes and checks every frame.

use m2tok_runtime::robot::piper::{id, mdeg_to_rad, rad_to_mdeg};
use m2tok_runtime::robot::{ArmLimits, HoldReason, PiperArm, RobotError, TickOutcome};
use socketcan::{CanFrame, CanSocket, EmbeddedFrame, Frame, Socket, StandardId};
use std::os::fd::{FromRawFd, OwnedFd};
use std::time::Duration;

fn socket_pair() -> (CanSocket, CanSocket) {
    let mut fds = [0; 2];
    // SAFETY: socketpair writes two new descriptors into `fds`.
    let r = unsafe { libc::socketpair(libc::AF_UNIX, libc::SOCK_SEQPACKET, 0, fds.as_mut_ptr()) };
    assert_eq!(r, 0, "socketpair");
    // SAFETY: both descriptors are fresh and owned from here on.
    let (a, b) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
    (CanSocket::from(a), CanSocket::from(b))
}

/// The fake arm's side: reads the next frame, with a timeout.
fn next(fake: &CanSocket) -> CanFrame {
    fake.read_frame_timeout(Duration::from_secs(2))
        .expect("a frame from the driver")
}

fn be_pair(f: &CanFrame) -> (i32, i32) {
    let d = f.data();
    (
        i32::from_be_bytes([d[0], d[1], d[2], d[3]]),
        i32::from_be_bytes([d[4], d[5], d[6], d[7]]),
    )
}

fn send(fake: &CanSocket, id: u16, data: [u8; 8]) {
    let f = CanFrame::new(StandardId::new(id).unwrap(), &data).unwrap();
    fake.write_frame(&f).unwrap();
}

#[test]
fn enable_mode_targets_and_gripper_frames_are_exact() {
    let (sock, fake) = socket_pair();
    let mut arm = PiperArm::on_socket(sock, "pair0", ArmLimits::piper()).unwrap();
    arm.enable(40).unwrap();
    let f = next(&fake);
    assert_eq!(
        (f.raw_id() as u16, &f.data()[..2]),
        (id::ENABLE, &[0x07, 0x02][..])
    );
    let f = next(&fake);
    assert_eq!(f.raw_id() as u16, id::MODE);
    assert_eq!(&f.data()[..4], &[0x01, 0x01, 40, 0x00]);

    let target = [0.5f32, 1.2, -0.7, 0.3, -0.2, 1.0, 0.25];
    let out = arm.tick(&target, false, false).unwrap();
    assert_eq!(
        out,
        TickOutcome::Stream {
            target,
            clamped: false
        }
    );
    let want_ids = [id::JOINT_12, id::JOINT_34, id::JOINT_56];
    for (k, want) in want_ids.iter().enumerate() {
        let f = next(&fake);
        assert_eq!(f.raw_id() as u16, *want);
        assert_eq!(f.data().len(), 8);
        let (a, b) = be_pair(&f);
        assert_eq!(
            (a, b),
            (rad_to_mdeg(target[2 * k]), rad_to_mdeg(target[2 * k + 1]))
        );
        assert!((mdeg_to_rad(a) - target[2 * k]).abs() < 1e-4);
    }
    let g = next(&fake);
    assert_eq!(g.raw_id() as u16, id::GRIPPER);
    let d = g.data();
    assert_eq!(i32::from_be_bytes([d[0], d[1], d[2], d[3]]), 17_500); // 0.25 × 70 mm in µm
    assert_eq!(u16::from_be_bytes([d[4], d[5]]), 1000);
    assert_eq!(d[6], 0x01);
    assert_eq!(arm.frames_sent(), 6);
}

#[test]
fn limits_steps_nan_and_estop_reach_the_wire_correctly() {
    let (sock, fake) = socket_pair();
    let mut arm = PiperArm::on_socket(sock, "pair1", ArmLimits::piper()).unwrap();
    // The arm reports where it is; the first command's step is limited from there.
    send(&fake, id::FB_12, {
        let mut d = [0u8; 8];
        d[..4].copy_from_slice(&0i32.to_be_bytes());
        d[4..].copy_from_slice(&rad_to_mdeg(1.0).to_be_bytes());
        d
    });
    send(&fake, id::FB_34, [0; 8]);
    send(&fake, id::FB_56, [0; 8]);
    send(&fake, id::FB_GRIPPER, [0; 8]);
    send(&fake, 0x123, [0; 8]); // not Piper feedback: ignored
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(arm.poll_feedback().unwrap(), 4);
    assert!((arm.feedback().joints[1] - 1.0).abs() < 1e-4);
    assert!(arm.seed_from_feedback());

    // J1 far beyond its limit and a big jump: clamped, then limited to one step.
    let out = arm
        .tick(&[9.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0], false, false)
        .unwrap();
    let TickOutcome::Stream { target, clamped } = out else {
        panic!("expected a stream, got {out:?}")
    };
    assert!(clamped && (target[0] - 0.05).abs() < 1e-6);
    let (a, _) = be_pair(&next(&fake));
    assert_eq!(a, rad_to_mdeg(0.05));
    for _ in 0..3 {
        next(&fake);
    }
    let before = arm.frames_sent();
    let mut nan = target;
    nan[4] = f32::NAN;
    assert_eq!(
        arm.tick(&nan, false, false).unwrap(),
        TickOutcome::Hold(HoldReason::NonFinite)
    );
    assert_eq!(
        arm.tick(&target, true, false).unwrap(),
        TickOutcome::Hold(HoldReason::Late)
    );
    assert_eq!(
        arm.tick(&target, false, true).unwrap(),
        TickOutcome::Hold(HoldReason::Stale)
    );
    assert_eq!(arm.frames_sent(), before, "a held tick streams nothing");
    arm.estop().unwrap();
    let f = next(&fake);
    assert_eq!((f.raw_id() as u16, f.data()[0]), (id::ESTOP, 0x01));
    assert_eq!(
        arm.tick(&target, false, false).unwrap(),
        TickOutcome::Hold(HoldReason::EStop)
    );
    arm.reset_estop().unwrap();
    assert_eq!(next(&fake).data()[0], 0x02);
    assert!(matches!(
        arm.tick(&target, false, false).unwrap(),
        TickOutcome::Stream { .. }
    ));
    // Nothing else was sent: the next frame is the resumed stream's first.
    assert_eq!(next(&fake).raw_id() as u16, id::JOINT_12);
}

#[test]
fn a_bus_that_goes_away_is_an_error_not_a_panic() {
    let (sock, fake) = socket_pair();
    let mut arm = PiperArm::on_socket(sock, "pair2", ArmLimits::piper()).unwrap();
    drop(fake);
    let r = arm.tick(&[0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5], false, false);
    assert!(matches!(r, Err(RobotError::Bus { .. })), "{r:?}");
    assert!(matches!(
        arm.poll_feedback(),
        Ok(0) | Err(RobotError::Bus { .. })
    ));
    // A missing interface is an error too.
    assert!(PiperArm::open("m2tok-no-such-can", ArmLimits::piper()).is_err());
}

#[test]
fn bad_limits_are_refused() {
    let (sock, _fake) = socket_pair();
    let mut l = ArmLimits::piper();
    l.min[2] = 5.0;
    assert!(matches!(
        PiperArm::on_socket(sock, "pair3", l),
        Err(RobotError::Config(_))
    ));
}
