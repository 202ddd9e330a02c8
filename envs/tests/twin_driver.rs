//! The driver against the controller twin, end to end over loopback TCP.
#![cfg(feature = "twin")]

use fowm_envs::real::protocol::{robot_state, set_state, Report};
use fowm_envs::real::twin::{Twin, TwinConfig, TwinScene};
use fowm_envs::real::{DriverError, ReportStream, XarmDriver};
use std::f32::consts::PI;
use std::time::Duration;

/// A twin on free loopback ports, running `speed` times faster than real time.
pub fn twin(scene: TwinScene, speed: f64) -> Twin {
    Twin::start(&TwinConfig {
        command_port: 0,
        report_port: 0,
        rich_port: 0,
        side_port: 0,
        scene,
        speed,
        ..TwinConfig::default()
    })
    .expect("the twin starts")
}

fn driver(twin: &Twin) -> XarmDriver {
    XarmDriver::connect(&twin.command_address().to_string(), Duration::from_secs(2)).unwrap()
}

#[test]
fn the_driver_moves_the_twin_and_reads_back_the_pose_it_reached() {
    let twin = twin(TwinScene::Pick, 5.0);
    let mut arm = driver(&twin);
    assert!(arm.version().unwrap().ends_with("v2.0.0"));
    let refused = arm.move_line([450.0, 20.0, 100.0, PI, 0.0, 0.0], 100.0, 1000.0);
    assert!(matches!(refused, Err(DriverError::NotReady { .. })), "{refused:?}");
    arm.arm().unwrap();
    assert_eq!(arm.state().unwrap(), robot_state::SLEEPING);
    arm.move_line([480.0, -30.0, 80.0, PI, 0.0, 0.0], 50.0, 1000.0).unwrap();
    assert_eq!(arm.state().unwrap(), robot_state::MOVING);
    arm.wait_until_still(Duration::from_secs(10)).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let pose = arm.tcp_pose().unwrap();
    for (axis, target) in [480.0, -30.0, 80.0].iter().enumerate() {
        assert!((pose[axis] - target).abs() < 5.0, "axis {axis}: {pose:?}");
    }
    assert!((pose[3].abs() - std::f32::consts::PI).abs() < 0.05, "pointing down: {pose:?}");
    let joints = arm.joints().unwrap();
    assert!(joints.iter().any(|j| j.abs() > 0.1), "{joints:?}");
}

#[test]
fn the_gripper_opens_and_closes_through_the_rs485_pass_through() {
    let twin = twin(TwinScene::Reach, 5.0);
    let mut arm = driver(&twin);
    arm.gripper_enable(true).unwrap();
    arm.gripper_set_position(0).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let closed = arm.gripper_position().unwrap();
    arm.gripper_set_position(850).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let open = arm.gripper_position().unwrap();
    assert!(closed < 100 && open > 750, "closed {closed}, open {open}");
}

#[test]
fn controller_errors_come_back_with_their_codes_and_clear() {
    let twin = twin(TwinScene::Reach, 5.0);
    let mut arm = driver(&twin);
    arm.arm().unwrap();
    twin.with_arm(|a| a.fault(22));
    let err = arm.move_line([450.0, 0.0, 100.0, PI, 0.0, 0.0], 100.0, 100.0).unwrap_err();
    assert!(matches!(err, DriverError::Controller { error_code: 22, .. }), "{err:?}");
    assert!(err.to_string().contains("error code 22"), "{err}");
    arm.arm().unwrap();
    assert_eq!(arm.status().unwrap().error_code, 0);
    arm.set_state(set_state::STOP).unwrap();
    assert_eq!(arm.state().unwrap(), robot_state::STOPPING);
}

#[test]
fn a_closed_connection_is_a_connection_error_and_a_new_one_works() {
    let twin = twin(TwinScene::Reach, 1.0);
    let address = twin.command_address().to_string();
    let mut arm = driver(&twin);
    arm.version().unwrap();
    twin.shutdown();
    let err = arm.version().unwrap_err();
    assert!(matches!(err, DriverError::Connection { .. }), "{err:?}");
    let refused = XarmDriver::connect(&address, Duration::from_millis(500)).err().unwrap();
    assert!(refused.to_string().contains(&address), "{refused}");
}

#[test]
fn both_report_streams_carry_the_state_and_pose() {
    let twin = twin(TwinScene::Reach, 1.0);
    for address in [twin.report_address(), twin.rich_report_address()] {
        let mut stream = std::net::TcpStream::connect(address).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let report = Report::read(&mut stream).unwrap().unwrap();
        assert_eq!(report.state, robot_state::STOPPING);
        assert!((report.pose[2] - 150.0).abs() < 5.0, "{report:?}");
    }
}

#[test]
fn the_report_stream_follows_a_move_and_ends_with_the_controller() {
    let twin = twin(TwinScene::Reach, 5.0);
    let reports =
        ReportStream::connect(&twin.report_address().to_string(), Duration::from_secs(2)).unwrap();
    let mut arm = driver(&twin);
    arm.arm().unwrap();
    arm.move_line([500.0, 60.0, 120.0, PI, 0.0, 0.0], 200.0, 1000.0).unwrap();
    arm.wait_until_still(Duration::from_secs(10)).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let report = reports.latest().expect("a report arrived");
    assert_eq!(report.state, robot_state::SLEEPING);
    assert!(
        (report.pose[0] - 500.0).abs() < 5.0 && (report.pose[1] - 60.0).abs() < 5.0,
        "{report:?}"
    );
    assert_eq!(report.enabled, 0xFF);
    assert!(reports.is_open());
    twin.shutdown();
    std::thread::sleep(Duration::from_millis(300));
    assert!(!reports.is_open(), "the stream ends when the controller goes away");
}

#[test]
fn garbage_frames_close_only_their_connection_and_the_twin_serves_on() {
    use std::io::{Read, Write};
    let twin = twin(TwinScene::Reach, 1.0);
    let mut healthy = driver(&twin);
    for garbage in
        [&[0u8, 1, 0, 2, 0, 0][..], &[0, 1, 0, 2, 0xFF, 0xFF, 1], b"GET / HTTP/1.1\r\n\r\n"]
    {
        let mut stream = std::net::TcpStream::connect(twin.command_address()).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        stream.write_all(garbage).unwrap();
        let mut rest = Vec::new();
        // The twin closes the connection (end of stream, or a reset), rather than waiting on it.
        let closed = match stream.read_to_end(&mut rest) {
            Ok(_) => true,
            Err(e) => e.kind() == std::io::ErrorKind::ConnectionReset,
        };
        assert!(closed && rest.is_empty(), "{garbage:?}: closed {closed}, reply {rest:?}");
    }
    // An unknown register is answered with the invalid bit, not dropped.
    let err = healthy.call(200, &[]).unwrap_err();
    assert!(matches!(err, DriverError::Controller { invalid: true, .. }), "{err:?}");
    assert!(healthy.version().unwrap().contains("v2.0.0"));
}

#[test]
fn a_controller_speaking_garbage_is_a_protocol_error_not_a_hang() {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        for (i, stream) in listener.incoming().enumerate() {
            let mut stream = stream.unwrap();
            let mut request = [0u8; 7];
            let _ = stream.read(&mut request);
            let reply: &[u8] = match i {
                0 => &[0, 1, 0, 2, 0, 2, 99, 0], // the wrong register
                1 => &[0, 1, 0, 2, 0xFF, 0xFF],  // an impossible length
                _ => &[0, 1, 0, 2, 0, 2, 41, 0], // a pose reply without its 24 bytes
            };
            let _ = stream.write_all(reply);
        }
    });
    let mut arm = XarmDriver::connect(&address, Duration::from_millis(500)).unwrap();
    assert!(matches!(arm.version(), Err(DriverError::Protocol { .. })));
    let mut arm = XarmDriver::connect(&address, Duration::from_millis(500)).unwrap();
    assert!(matches!(arm.version(), Err(DriverError::Protocol { .. })));
    let mut arm = XarmDriver::connect(&address, Duration::from_millis(500)).unwrap();
    let err = arm.tcp_pose().unwrap_err();
    assert!(matches!(err, DriverError::Protocol { .. }), "{err:?}");
    assert!(err.to_string().contains("6 floats"), "{err}");
}
