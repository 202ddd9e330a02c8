//! The MJCF of the xArm scene, with the task's own bodies spliced in, compiled once per task.

use fowm_proto::Error;
use mujoco_rs::prelude::MjModel;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

const BASE_XML: &str = include_str!("assets/xarm.xml");
const ASSETS_MARKER: &str = "<!--TASK_ASSETS-->";
const WORLDBODY_MARKER: &str = "<!--TASK_WORLDBODY-->";
const HAND_MARKER: &str = "<!--TASK_HAND-->";

/// What a task adds to the base scene.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash)]
pub struct SceneParts {
    /// MJCF elements inside `<asset>` (materials, textures).
    pub assets: String,
    /// MJCF elements inside `<worldbody>` (goal markers, objects).
    pub worldbody: String,
    /// MJCF elements inside link7, the hand's frame (z pointing out of the flange).
    pub hand: String,
}

/// The full MJCF of the base scene with `parts` spliced in.
pub fn scene_xml(parts: &SceneParts) -> String {
    BASE_XML
        .replacen(ASSETS_MARKER, &parts.assets, 1)
        .replacen(WORLDBODY_MARKER, &parts.worldbody, 1)
        .replacen(HAND_MARKER, &parts.hand, 1)
}

/// The compiled model of a scene, shared by every env of the process that uses the same parts.
/// Installs MuJoCo's error handler first ([`super::physics::install_error_handler`]).
pub fn compiled_model(parts: &SceneParts) -> Result<Arc<MjModel>, Error> {
    super::physics::install_error_handler();
    static CACHE: OnceLock<Mutex<HashMap<SceneParts, Arc<MjModel>>>> = OnceLock::new();
    let mut cache = CACHE.get_or_init(Default::default).lock().unwrap_or_else(|p| p.into_inner());
    if let Some(model) = cache.get(parts) {
        return Ok(model.clone());
    }
    let model = MjModel::from_xml_string(&scene_xml(parts))
        .map_err(|e| Error::internal(format!("the xArm scene failed to compile: {e}")))?;
    let model = Arc::new(model);
    cache.insert(parts.clone(), model.clone());
    Ok(model)
}

/// The mocap index of the mocap body `name` (robot targets, goal markers, obstacles).
pub fn mocap_index(model: &MjModel, name: &str) -> Result<usize, Error> {
    let body = model
        .name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_BODY, name)
        .ok_or_else(|| Error::internal(format!("the scene has no body {name:?}")))?;
    usize::try_from(model.body_mocapid()[body])
        .map_err(|_| Error::internal(format!("body {name:?} is not a mocap body")))
}

/// A mocap goal marker: a red shape without collision, moved by each env.
pub fn goal_marker_xml(name: &str, geom: &str) -> String {
    format!(
        r#"<body name="{name}" mocap="true" pos="1.55 0.3 0.6">
      <geom {geom} rgba="0.9 0.1 0.1 1" contype="0" conaffinity="0"/>
    </body>"#
    )
}
