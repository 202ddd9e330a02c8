//! `fowm-server render`: frames and expert episodes written as PNG and GIF files.

use fowm_tests::workspace_binary;
use std::process::Command;

fn render(args: &[&str]) -> std::process::Output {
    Command::new(workspace_binary("fowm-server"))
        .arg("render")
        .args(args)
        .output()
        .expect("run fowm-server render")
}

#[test]
fn writes_a_png_frame_and_a_gif_episode() {
    let dir = std::env::temp_dir().join(format!("fowm-render-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join("frame.png");
    let out = render(&[
        "--task",
        "xarm/push-cylinder-bright",
        "--seed",
        "2",
        "--out",
        png.to_str().unwrap(),
        "--size",
        "96",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(&std::fs::read(&png).unwrap()[..8], b"\x89PNG\r\n\x1a\n");

    let gif = dir.join("episode.gif");
    let out = render(&["--task", "xarm/reach", "--out", gif.to_str().unwrap(), "--size", "48"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary = String::from_utf8_lossy(&out.stdout);
    assert!(summary.contains("51 frames") && summary.contains("success true"), "{summary}");
    assert_eq!(&std::fs::read(&gif).unwrap()[..6], b"GIF89a");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_arguments_are_named_and_write_nothing() {
    let out = render(&["--task", "xarm/reach", "--out", "/tmp/fowm-nope.jpg"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains(".png or .gif"));
    let out = render(&["--task", "xarm/fly", "--out", "/tmp/fowm-nope.png"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown task"));
    assert!(!std::path::Path::new("/tmp/fowm-nope.png").exists());
}
