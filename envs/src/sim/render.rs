//! Offscreen rendering of xArm scenes: one render thread per process owns the OpenGL (EGL) context.
//!
//! Envs send a snapshot of their state (joint positions and mocap poses) to the render thread,
//! which poses its own copy of the model's data, draws the fixed camera's view and sends back the
//! pixels. One thread and one GL context serve every env of the process. Requests that queue up
//! while the thread is busy form a batch: each view is drawn into its own viewport of one offscreen
//! buffer per model, and the batch's pixels come back with one read.

use fowm_proto::Error;
use mujoco_rs::prelude::{
    MjData, MjModel, MjrContext, MjrRectangle, MjtObjBase, MjvCamera, MjvOption, MjvPerturb,
    MjvScene,
};
use mujoco_rs::renderer::MjRenderer;
use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock};

/// The camera the agent sees through.
pub const CAMERA: &str = "camera0";
/// The largest image side: the wire options' bound, which the scene's offscreen buffer
/// (`<global offwidth offheight>` in the MJCF) is sized to hold.
pub const MAX_IMAGE_SIZE: usize = fowm_proto::EnvOptions::MAX_IMAGE_SIZE as usize;

/// What the render thread needs to draw one env's state.
pub struct Snapshot {
    pub qpos: Vec<f64>,
    pub mocap_pos: Vec<[f64; 3]>,
    pub mocap_quat: Vec<[f64; 4]>,
}

impl Snapshot {
    pub fn of(data: &MjData<Arc<MjModel>>) -> Self {
        Self {
            qpos: data.qpos().to_vec(),
            mocap_pos: data.mocap_pos().to_vec(),
            mocap_quat: data.mocap_quat().to_vec(),
        }
    }
}

struct Request {
    model: Arc<MjModel>,
    snapshots: Vec<Snapshot>,
    size: usize,
    reply: mpsc::Sender<Result<Vec<Vec<u8>>, Error>>,
}

/// [`render_rgb`] as an env's frame: a uint8 array of shape 3×`size`×`size`.
pub fn render_frame(data: &MjData<Arc<MjModel>>, size: usize) -> Result<fowm_proto::Array, Error> {
    let pixels = render_rgb(data, size)?;
    Ok(fowm_proto::Array::from_u8(vec![3, size, size], pixels)
        .expect("render_rgb returns 3×size×size bytes"))
}

/// Renders `data`'s state from the agent camera as `size`×`size` RGB, channels first (3×H×W).
pub fn render_rgb(data: &MjData<Arc<MjModel>>, size: usize) -> Result<Vec<u8>, Error> {
    Ok(render_rgb_batch(&[data], size)?.pop().expect("one image per snapshot"))
}

/// Renders several states of one model in one batch (one pixel read), each as [`render_rgb`] does.
pub fn render_rgb_batch(
    datas: &[&MjData<Arc<MjModel>>],
    size: usize,
) -> Result<Vec<Vec<u8>>, Error> {
    if size == 0 || size > MAX_IMAGE_SIZE {
        return Err(Error::bad_request(format!(
            "image size {size} must be in 1..={MAX_IMAGE_SIZE}"
        )));
    }
    let Some(first) = datas.first() else { return Ok(Vec::new()) };
    let model = first.model_clone();
    if datas.iter().any(|d| !Arc::ptr_eq(&d.model_clone(), &model)) {
        return Err(Error::internal("a render batch must share one model"));
    }
    let (reply, result) = mpsc::channel();
    let request =
        Request { model, snapshots: datas.iter().map(|d| Snapshot::of(d)).collect(), size, reply };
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

/// Side of each model context's offscreen buffer (`<global offwidth offheight>` in the MJCF): a
/// batch tiles as many views as fit.
const BUFFER_SIDE: usize = MAX_IMAGE_SIZE;

/// What the render thread keeps per model: its GPU context (in the one GL context), a scene, and
/// a scratch copy of the data to pose.
struct ModelView {
    context: MjrContext,
    scene: MjvScene,
    data: MjData<Arc<MjModel>>,
    camera: MjvCamera,
    option: MjvOption,
}

/// The render thread: takes every queued request, draws each into its own viewport of one
/// offscreen buffer per (model, size) group, and reads each group's pixels back at once.
fn serve(requests: mpsc::Receiver<Request>) {
    // The first model's renderer creates the process's GL context and keeps it current on this
    // thread; it is never dropped, so that the model contexts below stay valid.
    let mut gl: Option<MjRenderer> = None;
    let mut views: HashMap<usize, ModelView> = HashMap::new();
    while let Ok(first) = requests.recv() {
        let mut batch = vec![first];
        batch.extend(requests.try_iter());
        let mut groups: Vec<(usize, usize, Vec<Request>)> = Vec::new();
        for request in batch {
            let key = (Arc::as_ptr(&request.model) as usize, request.size);
            match groups.iter_mut().find(|(m, s, _)| (*m, *s) == key) {
                Some((_, _, group)) => group.push(request),
                None => groups.push((key.0, key.1, vec![request])),
            }
        }
        for (model_key, size, group) in groups {
            let result =
                view_for(&mut gl, &mut views, model_key, &group[0].model).and_then(|view| {
                    let snapshots: Vec<&Snapshot> =
                        group.iter().flat_map(|r| &r.snapshots).collect();
                    let per_batch = (BUFFER_SIDE / size).pow(2);
                    let mut images = Vec::with_capacity(snapshots.len());
                    for chunk in snapshots.chunks(per_batch) {
                        images.extend(draw_batch(view, chunk, size)?);
                    }
                    Ok(images)
                });
            match result {
                Ok(images) => {
                    let mut images = images.into_iter();
                    for request in group {
                        let mine = images.by_ref().take(request.snapshots.len()).collect();
                        let _ = request.reply.send(Ok(mine));
                    }
                }
                Err(e) => group.into_iter().for_each(|r| drop(r.reply.send(Err(e.clone())))),
            }
        }
    }
}

fn view_for<'a>(
    gl: &mut Option<MjRenderer>,
    views: &'a mut HashMap<usize, ModelView>,
    key: usize,
    model: &Arc<MjModel>,
) -> Result<&'a mut ModelView, Error> {
    if gl.is_none() {
        let mut renderer = MjRenderer::builder().width(1).height(1).build(model).map_err(|e| {
            Error::internal(format!("offscreen rendering is unavailable (EGL): {e}"))
        })?;
        // One draw makes the context current on this thread.
        let mut data = MjData::new(model.clone());
        data.kinematics();
        renderer
            .sync_data(&mut data)
            .and_then(|_| renderer.render())
            .map_err(|e| Error::internal(format!("rendering failed: {e}")))?;
        *gl = Some(renderer);
    }
    let slot = match views.entry(key) {
        Entry::Occupied(view) => return Ok(view.into_mut()),
        Entry::Vacant(slot) => slot,
    };
    let camera = model
        .name_to_id(MjtObjBase::mjOBJ_CAMERA, CAMERA)
        .ok_or_else(|| Error::internal(format!("the scene has no camera {CAMERA:?}")))?;
    // SAFETY: this thread's GL context is current (made so above) and stays current for the
    // thread's whole life, which outlives every model context.
    let mut context = unsafe { MjrContext::new(model) };
    context.offscreen();
    Ok(slot.insert(ModelView {
        context,
        scene: MjvScene::new(model, model.ffi().ngeom as usize + 100),
        data: MjData::new(model.clone()),
        camera: MjvCamera::new_fixed(camera),
        option: MjvOption::default(),
    }))
}

/// Draws each snapshot into its own `size`² viewport, tiled row by row, reads the tiles back with
/// one pixel read, and returns each image channels first (3×H×W).
fn draw_batch(
    view: &mut ModelView,
    snapshots: &[&Snapshot],
    size: usize,
) -> Result<Vec<Vec<u8>>, Error> {
    // Each model context has its own offscreen framebuffer: bind this one (another model's batch
    // may have bound its own since).
    view.context.offscreen();
    let per_row = BUFFER_SIDE / size;
    let columns = snapshots.len().min(per_row);
    let rows = snapshots.len().div_ceil(per_row);
    for (i, snapshot) in snapshots.iter().enumerate() {
        let data = &mut view.data;
        data.qpos_mut().copy_from_slice(&snapshot.qpos);
        data.mocap_pos_mut().copy_from_slice(&snapshot.mocap_pos);
        data.mocap_quat_mut().copy_from_slice(&snapshot.mocap_quat);
        data.kinematics();
        data.camlight();
        view.scene.update(data, &view.option, &MjvPerturb::default(), &mut view.camera);
        let viewport = MjrRectangle::new(
            ((i % per_row) * size) as i32,
            ((i / per_row) * size) as i32,
            size as i32,
            size as i32,
        );
        view.scene.render(&viewport, &view.context);
    }
    let (width, height) = (columns * size, rows * size);
    let mut pixels = vec![0u8; width * height * 3];
    view.context
        .read_pixels(Some(&mut pixels), None, &MjrRectangle::new(0, 0, width as i32, height as i32))
        .map_err(|e| Error::internal(format!("reading pixels failed: {e}")))?;
    Ok((0..snapshots.len())
        .map(|i| {
            let (x0, y0) = ((i % per_row) * size, (i / per_row) * size);
            let plane = size * size;
            let mut chw = vec![0u8; 3 * plane];
            let (red, rest) = chw.split_at_mut(plane);
            let (green, blue) = rest.split_at_mut(plane);
            for row in 0..size {
                // OpenGL rows run bottom-up: image row 0 is the viewport's top row.
                let gl_row = y0 + size - 1 - row;
                let start = (gl_row * width + x0) * 3;
                let source = pixels[start..start + 3 * size].chunks_exact(3);
                let targets = row * size..(row + 1) * size;
                let (r, g, b) =
                    (&mut red[targets.clone()], &mut green[targets.clone()], &mut blue[targets]);
                for (col, rgb) in source.enumerate() {
                    (r[col], g[col], b[col]) = (rgb[0], rgb[1], rgb[2]);
                }
            }
            chw
        })
        .collect())
}
