//! The Piper driver against a fake Piper on the other end of a Unix `SOCK_SEQPACKET`
//! socketpair (16-byte `can_frame` records, as a CAN socket carries them; this machine's
//! kernel has no vcan). The fake decodes and checks every frame.

use m2tok_runtime::robot::piper::{id, mdeg_to_rad, rad_to_mdeg};
use m2tok_runtime::robot::{ArmLimits, HoldReason, PiperArm, RobotError, TickOutcome};
use m2tok_tests::can::{send_feedback, socket_pair};
use socketcan::{CanFrame, CanSocket, EmbeddedFrame, Frame, Socket, StandardId};
use std::time::Duration;

/// 50 Hz, ns.
const P: u64 = 20_000_000;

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
    let mut arm = PiperArm::on_socket(sock, "pair0", ArmLimits::piper(), P).unwrap();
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
    // The arm reports that it is at the target; one period later it is commanded there.
    assert!(send_feedback(&fake, &target));
    std::thread::sleep(Duration::from_millis(10));
    let t0 = 1_000_000_000;
    assert_eq!(arm.poll_feedback(t0).unwrap(), 4);
    let out = arm.tick(&target, None, t0 + P).unwrap();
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
    let mut arm = PiperArm::on_socket(sock, "pair1", ArmLimits::piper(), P).unwrap();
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
    let t0 = 1_000_000_000;
    assert_eq!(arm.poll_feedback(t0).unwrap(), 4);
    assert!((arm.feedback().joints[1] - 1.0).abs() < 1e-4);
    assert!(arm.seed_from_feedback(t0));

    // J1 far beyond its limit and a big jump: clamped, then limited to one period's
    // travel at 2.5 rad/s.
    let out = arm
        .tick(&[9.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0], None, t0 + P)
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
    let t = t0 + 2 * P;
    assert_eq!(
        arm.tick(&nan, None, t).unwrap(),
        TickOutcome::Hold(HoldReason::NonFinite)
    );
    for r in [HoldReason::Late, HoldReason::Stale, HoldReason::Stall] {
        assert_eq!(arm.tick(&target, Some(r), t).unwrap(), TickOutcome::Hold(r));
    }
    assert_eq!(arm.frames_sent(), before, "a held tick streams nothing");
    arm.estop().unwrap();
    let f = next(&fake);
    assert_eq!((f.raw_id() as u16, f.data()[0]), (id::ESTOP, 0x01));
    assert_eq!(
        arm.tick(&target, None, t).unwrap(),
        TickOutcome::Hold(HoldReason::EStop)
    );
    arm.reset_estop().unwrap();
    assert_eq!(next(&fake).data()[0], 0x02);
    assert!(matches!(
        arm.tick(&target, None, t + P).unwrap(),
        TickOutcome::Stream { .. }
    ));
    // Nothing else was sent: the next frame is the resumed stream's first.
    assert_eq!(next(&fake).raw_id() as u16, id::JOINT_12);
}

#[test]
fn a_bus_that_goes_away_is_an_error_not_a_panic() {
    let (sock, fake) = socket_pair();
    let mut arm = PiperArm::on_socket(sock, "pair2", ArmLimits::piper(), P).unwrap();
    let q = [0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5];
    assert!(send_feedback(&fake, &q));
    std::thread::sleep(Duration::from_millis(10));
    arm.poll_feedback(1).unwrap();
    drop(fake);
    let r = arm.tick(&q, None, 1 + P);
    assert!(matches!(r, Err(RobotError::Bus { .. })), "{r:?}");
    assert!(matches!(
        arm.poll_feedback(2),
        Ok(0) | Err(RobotError::Bus { .. })
    ));
    // A missing interface is an error too.
    assert!(PiperArm::open("m2tok-no-such-can", ArmLimits::piper(), P).is_err());
}

#[test]
fn bad_limits_are_refused() {
    let (sock, _fake) = socket_pair();
    let mut l = ArmLimits::piper();
    l.min[2] = 5.0;
    assert!(matches!(
        PiperArm::on_socket(sock, "pair3", l, P),
        Err(RobotError::Config(_))
    ));
}

#[test]
fn an_arm_is_never_commanded_before_or_without_its_feedback() {
    let (sock, fake) = socket_pair();
    let mut arm = PiperArm::on_socket(sock, "pair4", ArmLimits::piper(), P).unwrap();
    // No feedback yet: however reasonable the target, nothing is sent.
    let far = [2.0f32, 2.0, -2.0, 1.5, 1.0, 3.0, 1.0];
    let mut t = 1_000_000_000;
    for _ in 0..5 {
        assert_eq!(
            arm.tick(&far, None, t).unwrap(),
            TickOutcome::Hold(HoldReason::NoFeedback)
        );
        t += P;
    }
    assert_eq!(arm.frames_sent(), 0);
    assert_eq!(arm.idle_reason(), Some(HoldReason::NoFeedback));
    // Part of the feedback is not enough.
    send(&fake, id::FB_12, [0; 8]);
    std::thread::sleep(Duration::from_millis(10));
    arm.poll_feedback(t).unwrap();
    assert_eq!(
        arm.tick(&far, None, t).unwrap(),
        TickOutcome::Hold(HoldReason::NoFeedback)
    );
    // The whole position arrives: the first command moves from there, one period's
    // travel at the speed limit, not to the far target.
    let home = [0.1f32, 0.5, -0.5, 0.0, 0.0, 0.0, 0.2];
    assert!(send_feedback(&fake, &home));
    std::thread::sleep(Duration::from_millis(10));
    arm.poll_feedback(t).unwrap();
    t += P;
    let TickOutcome::Stream { target, clamped } = arm.tick(&far, None, t).unwrap() else {
        panic!("fresh feedback: the arm streams")
    };
    assert!(clamped);
    for j in 0..6 {
        assert!(
            (target[j] - home[j]).abs() <= 2.5 * 0.02 + 1e-4,
            "joint {j}: {} from {}",
            target[j],
            home[j]
        );
    }
    // Feedback goes silent past the timeout: the arm holds and is re-seeded when its
    // feedback returns (it may have been moved meanwhile).
    t += 600_000_000;
    assert_eq!(
        arm.tick(&far, None, t).unwrap(),
        TickOutcome::Hold(HoldReason::NoFeedback)
    );
    let moved = [-0.3f32, 0.8, -0.2, 0.0, 0.0, 0.0, 0.0];
    assert!(send_feedback(&fake, &moved));
    std::thread::sleep(Duration::from_millis(10));
    arm.poll_feedback(t).unwrap();
    let TickOutcome::Stream { target, .. } = arm.tick(&moved, None, t + P).unwrap() else {
        panic!("feedback is back: the arm streams")
    };
    assert!(
        (target[0] - moved[0]).abs() < 1e-4,
        "re-seeded at {target:?}"
    );
}
