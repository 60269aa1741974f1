//! The headless wgpu camera. All environments of a process share one device; a frame of N
//! environments is N render passes into the layers of two array textures (RGB and labels), one
//! submission and one read-back of each texture.

use crate::episode::CameraPose;
use crate::mesh::{Chunk, MINOR_DISTANCE, Mesh, Vertex};
use crate::weather::WeatherParams;
use bytemuck::{Pod, Zeroable};
use nalgebra::{Matrix4, Point3, Vector3, Vector4};
use std::sync::Arc;

pub use latentdrive_common::image::{IMAGE_SIZE, LABEL_BYTES, RGB_BYTES};

const NEAR: f32 = 0.1;
const FAR: f32 = 160.0;
const UNIFORM_STRIDE: u64 = 256;
const RGB_ROW: u32 = IMAGE_SIZE * 4;
const LABEL_ROW: u32 = 256; // 128 bytes padded to wgpu's 256-byte row alignment

/// Rendering failures.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "no graphics adapter found ({0}); on a machine without a GPU install Mesa's software \
         Vulkan: apt-get install -y mesa-vulkan-drivers libvulkan1"
    )]
    NoAdapter(String),
    #[error("cannot open the graphics device: {0}")]
    Device(String),
    #[error("reading the frame back failed: {0}")]
    Readback(String),
    #[error("{views} views requested but the renderer has {layers} layers")]
    TooManyViews { views: usize, layers: usize },
}

/// The device every renderer of a process shares.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: wgpu::AdapterInfo,
}

impl Gpu {
    /// Opens the best adapter (`WGPU_BACKEND`, `WGPU_ADAPTER_NAME` and wgpu's other variables
    /// are honoured) and logs which it is.
    pub fn new() -> Result<Arc<Gpu>, RenderError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        if std::env::var_os("WGPU_BACKEND").is_none() {
            desc.backends = wgpu::Backends::PRIMARY;
        }
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..Default::default()
        }))
        .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        tracing::info!(
            adapter = %info.name,
            backend = ?info.backend,
            device_type = ?info.device_type,
            driver = %info.driver_info,
            "graphics adapter"
        );
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("latentdrive"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device(e.to_string()))?;
        Ok(Arc::new(Gpu {
            device,
            queue,
            adapter: info,
        }))
    }

    /// "name (backend, type)", for logs and benchmark reports.
    pub fn adapter_name(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.adapter.name, self.adapter.backend, self.adapter.device_type
        )
    }
}

/// A track mesh resident on the device.
pub struct GpuMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    chunks: Vec<Chunk>,
}

impl GpuMesh {
    pub fn upload(gpu: &Gpu, mesh: &Mesh) -> GpuMesh {
        use wgpu::util::DeviceExt;
        let vertices = gpu
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("track vertices"),
                contents: bytemuck::cast_slice(&mesh.vertices),
                usage: wgpu::BufferUsages::VERTEX,
            });
        let indices = gpu
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("track indices"),
                contents: bytemuck::cast_slice(&mesh.indices),
                usage: wgpu::BufferUsages::INDEX,
            });
        GpuMesh {
            vertices,
            indices,
            chunks: mesh.chunks.clone(),
        }
    }
}

/// What one camera sees: which track, from where, in which weather.
pub struct View<'a> {
    pub mesh: &'a GpuMesh,
    pub camera: CameraPose,
    pub weather: WeatherParams,
    pub dashed_centre: bool,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ViewUniform {
    view_proj: [[f32; 4]; 4],
    eye: [f32; 4],
    sun_dir: [f32; 4],
    sun_color: [f32; 4],
    ambient: [f32; 4],
    sky: [f32; 4],
    fog: [f32; 4],
    params: [f32; 4],
    /// xyz: where the headlights point (the heading, 8° down), w: their strength.
    head: [f32; 4],
    /// x: rain streaks.
    extra: [f32; 4],
}

fn v4(a: [f32; 3], w: f32) -> [f32; 4] {
    [a[0], a[1], a[2], w]
}

/// View-projection matrix of a camera: right-handed, z up, reversed depth (1 near, 0 far).
pub fn view_projection(camera: &CameraPose) -> Matrix4<f32> {
    let eye = Point3::from(camera.eye);
    let forward = Vector3::new(
        camera.yaw.cos() * camera.pitch.cos(),
        camera.yaw.sin() * camera.pitch.cos(),
        -camera.pitch.sin(),
    );
    let view = Matrix4::look_at_rh(&eye, &(eye + forward), &Vector3::z());
    let f = 1.0 / (camera.fov / 2.0).tan();
    let a = NEAR / (FAR - NEAR);
    let b = FAR * NEAR / (FAR - NEAR);
    #[rustfmt::skip]
    let proj = Matrix4::new(
        f,   0.0, 0.0,  0.0,
        0.0, f,   0.0,  0.0,
        0.0, 0.0, a,    b,
        0.0, 0.0, -1.0, 0.0,
    );
    proj * view
}

/// Frustum planes (inward normals) of a view-projection matrix, for culling.
fn frustum_planes(m: &Matrix4<f32>) -> [Vector4<f32>; 6] {
    let r = |i: usize| m.row(i).transpose();
    let planes = [
        r(3) + r(0),
        r(3) - r(0),
        r(3) + r(1),
        r(3) - r(1),
        r(2),        // far (depth 0)
        r(3) - r(2), // near (depth 1)
    ];
    planes.map(|p| p / p.xyz().norm())
}

fn sphere_visible(planes: &[Vector4<f32>; 6], c: &Chunk) -> bool {
    planes
        .iter()
        .all(|p| p.x * c.center[0] + p.y * c.center[1] + p.z * c.center[2] + p.w >= -c.radius)
}

/// Index ranges a camera at `eye` must draw: the visible chunks (with their minor geometry
/// when near), adjacent ranges merged, and the ground (chunk 0) last.
fn visible_ranges(
    mesh: &GpuMesh,
    view_proj: &Matrix4<f32>,
    eye: [f32; 3],
) -> Vec<std::ops::Range<u32>> {
    let planes = frustum_planes(view_proj);
    let mut ranges: Vec<std::ops::Range<u32>> = Vec::new();
    let order = (1..mesh.chunks.len()).chain(std::iter::once(0));
    for k in order {
        let c = &mesh.chunks[k];
        if c.index_count() == 0 || (k > 0 && !sphere_visible(&planes, c)) {
            continue;
        }
        let dist =
            ((c.center[0] - eye[0]).powi(2) + (c.center[1] - eye[1]).powi(2)).sqrt() - c.radius;
        let count = if dist < MINOR_DISTANCE {
            c.index_count()
        } else {
            c.major_count
        };
        let r = c.first_index..c.first_index + count;
        match ranges.last_mut() {
            Some(last) if last.end == r.start => last.end = r.end,
            _ => ranges.push(r),
        }
    }
    ranges
}

/// Renders many cameras per frame into array-texture layers and reads them back.
pub struct Renderer {
    gpu: Arc<Gpu>,
    layers: usize,
    pipeline: wgpu::RenderPipeline,
    uniforms: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    rgb: wgpu::Texture,
    labels: wgpu::Texture,
    rgb_views: Vec<wgpu::TextureView>,
    label_views: Vec<wgpu::TextureView>,
    depth: wgpu::TextureView,
    rgb_readback: wgpu::Buffer,
    label_readback: wgpu::Buffer,
    rgb_out: Vec<u8>,
    labels_out: Vec<u8>,
    uniform_scratch: Vec<u8>,
    /// Triangles submitted by the last frame, for benchmarks.
    pub last_triangles: u64,
}

impl Renderer {
    /// A renderer for up to `layers` cameras per frame.
    // Long because wgpu's setup is one description after another (shader, layouts, textures,
    // buffers, pipeline), each needing the handles made before it.
    pub fn new(gpu: Arc<Gpu>, layers: usize) -> Renderer {
        let layers = layers.max(1);
        let device = &gpu.device;
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("camera"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let bind_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: true,
                    min_binding_size: wgpu::BufferSize::new(
                        std::mem::size_of::<ViewUniform>() as u64
                    ),
                },
                count: None,
            }],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("camera"),
            bind_group_layouts: &[Some(&bind_layout)],
            immediate_size: 0,
        });
        let attributes = wgpu::vertex_attr_array![
            0 => Float32x3, 1 => Unorm8x4, 2 => Uint32, 3 => Float32x2
        ];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("camera"),
            layout: Some(&layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<Vertex>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attributes,
                })],
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                front_face: wgpu::FrontFace::Ccw,
                cull_mode: Some(wgpu::Face::Back),
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: wgpu::TextureFormat::Depth32Float,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Greater),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[
                    Some(wgpu::ColorTargetState {
                        format: wgpu::TextureFormat::Rgba8Unorm,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    }),
                    Some(wgpu::ColorTargetState {
                        format: wgpu::TextureFormat::R8Uint,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    }),
                ],
            }),
            multiview_mask: None,
            cache: None,
        });
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("views"),
            size: UNIFORM_STRIDE * layers as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("views"),
            layout: &bind_layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniforms,
                    offset: 0,
                    size: wgpu::BufferSize::new(std::mem::size_of::<ViewUniform>() as u64),
                }),
            }],
        });
        let size = wgpu::Extent3d {
            width: IMAGE_SIZE,
            height: IMAGE_SIZE,
            depth_or_array_layers: layers as u32,
        };
        let target = |label, format| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            })
        };
        let rgb = target("rgb", wgpu::TextureFormat::Rgba8Unorm);
        let labels = target("labels", wgpu::TextureFormat::R8Uint);
        let layer_views = |t: &wgpu::Texture| -> Vec<wgpu::TextureView> {
            (0..layers as u32)
                .map(|i| {
                    t.create_view(&wgpu::TextureViewDescriptor {
                        dimension: Some(wgpu::TextureViewDimension::D2),
                        base_array_layer: i,
                        array_layer_count: Some(1),
                        ..Default::default()
                    })
                })
                .collect()
        };
        let rgb_views = layer_views(&rgb);
        let label_views = layer_views(&labels);
        let depth = device
            .create_texture(&wgpu::TextureDescriptor {
                label: Some("depth"),
                size: wgpu::Extent3d {
                    width: IMAGE_SIZE,
                    height: IMAGE_SIZE,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Depth32Float,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
                view_formats: &[],
            })
            .create_view(&Default::default());
        let readback = |label, row: u32| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: (row * IMAGE_SIZE) as u64 * layers as u64,
                usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                mapped_at_creation: false,
            })
        };
        let rgb_readback = readback("rgb readback", RGB_ROW);
        let label_readback = readback("label readback", LABEL_ROW);
        Renderer {
            layers,
            pipeline,
            uniforms,
            bind_group,
            rgb,
            labels,
            rgb_views,
            label_views,
            depth,
            rgb_readback,
            label_readback,
            rgb_out: vec![0; RGB_BYTES * layers],
            labels_out: vec![0; LABEL_BYTES * layers],
            uniform_scratch: vec![0; UNIFORM_STRIDE as usize * layers],
            last_triangles: 0,
            gpu,
        }
    }

    pub fn layers(&self) -> usize {
        self.layers
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// Renders `views` (view `i` into layer `i`) and reads them back: afterwards
    /// [`Renderer::rgb`] and [`Renderer::labels`] of `0..views.len()` hold the frames.
    // Long because a frame is one command encoder: the uploads, the render pass, the copies
    // and the read-back are recorded on it in order.
    pub fn render(&mut self, views: &[View<'_>]) -> Result<(), RenderError> {
        let n = views.len();
        if n > self.layers {
            return Err(RenderError::TooManyViews {
                views: n,
                layers: self.layers,
            });
        }
        if n == 0 {
            return Ok(());
        }
        let mut ranges = Vec::with_capacity(n);
        for (i, view) in views.iter().enumerate() {
            let vp = view_projection(&view.camera);
            let w = &view.weather;
            let u = ViewUniform {
                view_proj: vp.into(),
                eye: v4(view.camera.eye, 1.0),
                sun_dir: v4(w.sun_dir, 0.0),
                sun_color: v4(w.sun_color, 0.0),
                ambient: v4(w.ambient, 0.0),
                sky: v4(w.sky_horizon, 0.0),
                fog: v4(w.fog_color, w.fog_density),
                params: [
                    w.wetness,
                    w.saturation,
                    w.exposure,
                    if view.dashed_centre { 1.0 } else { 0.0 },
                ],
                // Dipped beams: along the heading, aimed 8° down at the road.
                head: [
                    view.camera.yaw.cos() * 0.990,
                    view.camera.yaw.sin() * 0.990,
                    -0.139,
                    w.headlights,
                ],
                extra: [w.rain, 0.0, 0.0, 0.0],
            };
            let at = i * UNIFORM_STRIDE as usize;
            self.uniform_scratch[at..at + std::mem::size_of::<ViewUniform>()]
                .copy_from_slice(bytemuck::bytes_of(&u));
            ranges.push(visible_ranges(view.mesh, &vp, view.camera.eye));
        }
        let gpu = &self.gpu;
        gpu.queue.write_buffer(
            &self.uniforms,
            0,
            &self.uniform_scratch[..n * UNIFORM_STRIDE as usize],
        );
        let mut encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("frame"),
            });
        let mut triangles = 0u64;
        for (i, view) in views.iter().enumerate() {
            let sky = view.weather.sky_horizon;
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: None,
                color_attachments: &[
                    Some(wgpu::RenderPassColorAttachment {
                        view: &self.rgb_views[i],
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color {
                                r: sky[0] as f64,
                                g: sky[1] as f64,
                                b: sky[2] as f64,
                                a: 1.0,
                            }),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                    Some(wgpu::RenderPassColorAttachment {
                        view: &self.label_views[i],
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.depth,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(0.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.bind_group, &[(i as u64 * UNIFORM_STRIDE) as u32]);
            pass.set_vertex_buffer(0, view.mesh.vertices.slice(..));
            pass.set_index_buffer(view.mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
            for r in &ranges[i] {
                triangles += ((r.end - r.start) / 3) as u64;
                pass.draw_indexed(r.clone(), 0, 0..1);
            }
        }
        let copy = |encoder: &mut wgpu::CommandEncoder, texture: &wgpu::Texture, buffer, row| {
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(row),
                        rows_per_image: Some(IMAGE_SIZE),
                    },
                },
                wgpu::Extent3d {
                    width: IMAGE_SIZE,
                    height: IMAGE_SIZE,
                    depth_or_array_layers: n as u32,
                },
            );
        };
        copy(&mut encoder, &self.rgb, &self.rgb_readback, RGB_ROW);
        copy(&mut encoder, &self.labels, &self.label_readback, LABEL_ROW);
        gpu.queue.submit(Some(encoder.finish()));
        self.last_triangles = triangles;

        let rgb_len = (RGB_ROW * IMAGE_SIZE) as u64 * n as u64;
        let label_len = (LABEL_ROW * IMAGE_SIZE) as u64 * n as u64;
        let rgb_slice = self.rgb_readback.slice(..rgb_len);
        let label_slice = self.label_readback.slice(..label_len);
        let (tx, rx) = std::sync::mpsc::channel();
        let tx2 = tx.clone();
        rgb_slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        label_slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx2.send(r);
        });
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        for _ in 0..2 {
            rx.recv()
                .map_err(|e| RenderError::Readback(e.to_string()))?
                .map_err(|e| RenderError::Readback(e.to_string()))?;
        }
        {
            let data = rgb_slice
                .get_mapped_range()
                .map_err(|e| RenderError::Readback(e.to_string()))?;
            for (src, dst) in data
                .chunks_exact(4)
                .zip(self.rgb_out[..n * RGB_BYTES].chunks_exact_mut(3))
            {
                dst.copy_from_slice(&src[..3]);
            }
            let data = label_slice
                .get_mapped_range()
                .map_err(|e| RenderError::Readback(e.to_string()))?;
            for (src, dst) in data
                .chunks_exact(LABEL_ROW as usize)
                .zip(self.labels_out[..n * LABEL_BYTES].chunks_exact_mut(IMAGE_SIZE as usize))
            {
                dst.copy_from_slice(&src[..IMAGE_SIZE as usize]);
            }
        }
        self.rgb_readback.unmap();
        self.label_readback.unmap();
        Ok(())
    }

    /// RGB of view `i` of the last frame: 128×128×3, rows top to bottom.
    pub fn rgb(&self, i: usize) -> &[u8] {
        &self.rgb_out[i * RGB_BYTES..(i + 1) * RGB_BYTES]
    }

    /// Labels of view `i` of the last frame: 128×128 class ids.
    pub fn labels(&self, i: usize) -> &[u8] {
        &self.labels_out[i * LABEL_BYTES..(i + 1) * LABEL_BYTES]
    }
}
