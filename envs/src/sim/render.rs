//! Offscreen rendering of xArm scenes: one render thread per process owns the OpenGL (EGL) context.
//!
//! Envs send a snapshot of their state (joint positions and mocap poses) to the render thread,
//! which poses its own copy of the model's data, draws the fixed camera's view and sends back the
//! pixels. One thread and one GL context serve every env of the process; the thread keeps one
//! renderer per (model, image size).

use fowm_proto::Error;
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase, MjvCamera};
use mujoco_rs::renderer::MjRenderer;
use std::collections::HashMap;
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock};

/// The camera the agent sees through.
pub const CAMERA: &str = "camera0";
/// The largest image side the scene's offscreen buffer holds (`<global offwidth>` in the MJCF).
pub const MAX_IMAGE_SIZE: usize = 1024;

/// What the render thread needs to draw one env's state.
pub struct Snapshot {
    pub qpos: Vec<f64>,
    pub mocap_pos: Vec<[f64; 3]>,
    pub mocap_quat: Vec<[f64; 4]>,
}

impl Snapshot {
    pub fn of(data: &MjData<Arc<MjModel>>) -> Self {
        Self { qpos: data.qpos().to_vec(), mocap_pos: data.mocap_pos().to_vec(), mocap_quat: data.mocap_quat().to_vec() }
    }
}

struct Request {
    model: Arc<MjModel>,
    snapshot: Snapshot,
    size: usize,
    reply: mpsc::Sender<Result<Vec<u8>, Error>>,
}

/// Renders `data`'s state from the agent camera as `size`×`size` RGB, channels first (3×H×W).
pub fn render_rgb(data: &MjData<Arc<MjModel>>, size: usize) -> Result<Vec<u8>, Error> {
    if size == 0 || size > MAX_IMAGE_SIZE {
        return Err(Error::bad_request(format!("image size {size} must be in 1..={MAX_IMAGE_SIZE}")));
    }
    let (reply, result) = mpsc::channel();
    let request = Request { model: data.model_clone(), snapshot: Snapshot::of(data), size, reply };
    render_thread()?
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .send(request)
        .map_err(|_| Error::internal("the render thread has stopped"))?;
    result.recv().map_err(|_| Error::internal("the render thread stopped while rendering"))?
}

/// The queue of the process's render thread, started on first use.
fn render_thread() -> Result<&'static Mutex<mpsc::Sender<Request>>, Error> {
    static QUEUE: OnceLock<Result<Mutex<mpsc::Sender<Request>>, String>> = OnceLock::new();
    QUEUE
        .get_or_init(|| {
            let (send, receive) = mpsc::channel::<Request>();
            std::thread::Builder::new()
                .name("render".into())
                .spawn(move || serve(receive))
                .map(|_| Mutex::new(send))
                .map_err(|e| format!("cannot start the render thread: {e}"))
        })
        .as_ref()
        .map_err(|e| Error::internal(e.clone()))
}

/// A renderer and a scratch copy of the data for one model at one size.
struct View {
    renderer: MjRenderer,
    data: MjData<Arc<MjModel>>,
}

fn serve(requests: mpsc::Receiver<Request>) {
    let mut views: HashMap<(usize, usize), View> = HashMap::new();
    for request in requests {
        let key = (Arc::as_ptr(&request.model) as usize, request.size);
        let result = match views.entry(key) {
            std::collections::hash_map::Entry::Occupied(e) => Ok(e.into_mut()),
            std::collections::hash_map::Entry::Vacant(e) => new_view(&request.model, request.size).map(|v| e.insert(v)),
        }
        .and_then(|view| draw(view, &request.snapshot, request.size));
        let _ = request.reply.send(result);
    }
}

fn new_view(model: &Arc<MjModel>, size: usize) -> Result<View, Error> {
    let camera = model
        .name_to_id(MjtObjBase::mjOBJ_CAMERA, CAMERA)
        .ok_or_else(|| Error::internal(format!("the scene has no camera {CAMERA:?}")))?;
    let mut renderer = MjRenderer::builder()
        .width(size as u32)
        .height(size as u32)
        .build(model)
        .map_err(|e| Error::internal(format!("offscreen rendering is unavailable (EGL): {e}")))?;
    renderer.set_camera(MjvCamera::new_fixed(camera));
    Ok(View { renderer, data: MjData::new(model.clone()) })
}

fn draw(view: &mut View, snapshot: &Snapshot, size: usize) -> Result<Vec<u8>, Error> {
    let data = &mut view.data;
    data.qpos_mut().copy_from_slice(&snapshot.qpos);
    data.mocap_pos_mut().copy_from_slice(&snapshot.mocap_pos);
    data.mocap_quat_mut().copy_from_slice(&snapshot.mocap_quat);
    data.kinematics();
    data.camlight();
    let failed = |e: mujoco_rs::renderer::RendererError| Error::internal(format!("rendering failed: {e}"));
    view.renderer.sync_data(data).map_err(failed)?;
    view.renderer.render().map_err(failed)?;
    let hwc = view.renderer.rgb_flat().ok_or_else(|| Error::internal("the renderer produced no RGB image"))?;
    Ok(to_channels_first(hwc, size))
}

/// Rearranges row-major H×W×3 pixels into 3×H×W.
fn to_channels_first(hwc: &[u8], size: usize) -> Vec<u8> {
    let plane = size * size;
    let mut chw = vec![0u8; 3 * plane];
    for (i, pixel) in hwc.chunks_exact(3).take(plane).enumerate() {
        for c in 0..3 {
            chw[c * plane + i] = pixel[c];
        }
    }
    chw
}
