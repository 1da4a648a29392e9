//! Scene files: the shipped scenes parse, and bad ones fail with the file, field and value named.

use std::path::Path;

use idp3::scene::{Scene, SceneError};

fn lab_text() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/lab.toml")).unwrap()
}

fn parse_err(text: &str) -> String {
    match Scene::parse(text, "test.toml") {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn shipped_scenes_parse() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "toml") {
            Scene::load(&p).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 1);
    let lab = Scene::lab();
    assert_eq!(lab.name, "lab");
    let cup = &lab.objects[0];
    assert_eq!(cup.kind, "cup");
    assert_eq!(
        cup.spawn.size,
        [0.10, 0.20],
        "the paper's 10 cm x 20 cm region"
    );
}

/// Every shipped scene file is embedded under its file stem, with the same content, and its
/// `name` is that stem, so experiments can name scenes from any directory.
#[test]
fn every_shipped_scene_is_embedded_by_name() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes");
    let mut stems = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "toml") {
            let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
            let embedded = Scene::builtin(&stem)
                .unwrap_or_else(|| panic!("{stem} is not in BUILTIN_SCENES"))
                .unwrap();
            assert_eq!(embedded, Scene::load(&p).unwrap(), "{stem}");
            assert_eq!(embedded.name, stem);
            stems.push(stem);
        }
    }
    assert_eq!(stems.len(), idp3::scene::BUILTIN_SCENES.len());
    let base = std::path::Path::new(dir);
    assert_eq!(Scene::resolve("kitchen", base).unwrap().name, "kitchen");
    assert_eq!(Scene::resolve("office.toml", base).unwrap().name, "office");
    let msg = Scene::resolve("garage", base).unwrap_err().to_string();
    assert!(
        msg.contains("garage") && msg.contains("meeting_room"),
        "{msg}"
    );
}

#[test]
fn unknown_key_is_named() {
    let text = lab_text().replace("height = 0.72", "height = 0.72\nheigth = 0.7");
    let msg = parse_err(&text);
    assert!(msg.contains("test.toml") && msg.contains("heigth"), "{msg}");
    assert!(!msg.ends_with('\n'), "{msg:?}");
    let e = Scene::parse(&text, "test.toml").unwrap_err();
    assert!(
        std::error::Error::source(&e).is_some(),
        "the TOML error is kept as the source: {e:?}"
    );
}

#[test]
fn negative_size_is_named() {
    let text = lab_text().replace("size = [0.70, 1.20, 0.04]", "size = [-0.70, 1.20, 0.04]");
    let msg = parse_err(&text);
    assert!(
        msg.contains("table.size[0]") && msg.contains("-0.7") && msg.contains("positive"),
        "{msg}"
    );
}

#[test]
fn object_inside_the_table_is_rejected() {
    let text = lab_text().replace(
        "spawn = { center = [0.42, -0.14], size = [0.10, 0.20], yaw = [-3.14159, 3.14159] }",
        "spawn = { center = [0.42, -0.14], size = [0.10, 0.20], z = 0.65 }",
    );
    let msg = parse_err(&text);
    assert!(
        msg.contains("objects[0].spawn.z")
            && msg.contains("0.65")
            && msg.contains("inside the table"),
        "{msg}"
    );
    let text = lab_text().replace("center = [0.42, -0.14]", "center = [1.5, -0.14]");
    let msg = parse_err(&text);
    assert!(
        msg.contains("objects[0].spawn.center") && msg.contains("does not lie on the table"),
        "{msg}"
    );
}

#[test]
fn missing_file_and_bad_values_are_named() {
    let e = Scene::load(Path::new("/nonexistent/scene.toml")).unwrap_err();
    assert!(
        matches!(e, SceneError::Io { .. }) && e.to_string().contains("/nonexistent/scene.toml"),
        "{e}"
    );
    let msg = parse_err(&lab_text().replace("lift = 0.80 ", "lift = 1.90 "));
    assert!(msg.contains("cart.lift") && msg.contains("1.9"), "{msg}");
    let msg =
        parse_err(&lab_text().replace("color = [0.85, 0.20, 0.15]", "color = [1.85, 0.20, 0.15]"));
    assert!(msg.contains("objects[0].color"), "{msg}");
    let msg = parse_err(&lab_text().replace("mass = 0.08", "mass = 0.0"));
    assert!(msg.contains("objects[0].mass"), "{msg}");
    let msg = parse_err(&lab_text().replace("type = \"cup\"", "type = \"teapot\""));
    assert!(msg.contains("teapot"), "{msg}");
    let msg = parse_err("name = \"x\"\n[cart]\nx = 0\n");
    assert!(
        msg.contains("test.toml") && msg.contains("missing field"),
        "{msg}"
    );
}

#[test]
fn sampling_is_seeded_and_stays_in_the_spawn_region() {
    let lab = Scene::lab();
    let a = lab.sample(3);
    assert_eq!(a, lab.sample(3));
    assert_ne!(a, lab.sample(4));
    for seed in 0..200 {
        let inst = lab.sample(seed);
        let ([x, y, z], _) = inst.object_poses[0];
        assert!(
            (x - 0.42).abs() <= 0.05 + 1e-9 && (y + 0.14).abs() <= 0.10 + 1e-9,
            "{x} {y}"
        );
        assert_eq!(z, lab.table.height);
        assert!((inst.cart_x).abs() <= 0.01 + 1e-9);
    }
}
