use crate::{Gpu, GpuError};
use std::collections::HashMap;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::ThreadId;
use wgpu::util::DeviceExt;

/// The engine's own account of the GPU memory it holds: bytes of live tensors and kept
/// scratch buffers, and the most there ever were at once (since the last reset); and
/// the buffers of dropped scratch tensors kept for reuse.
#[derive(Debug, Default)]
pub(crate) struct MemoryTracker {
    current: AtomicU64,
    peak: AtomicU64,
    scratch: Mutex<Scratch>,
}

/// Dropped scratch buffers are kept, by size, only while exactly one [`crate::Schedule`]
/// is open and only on its thread: reuse is then ordered by that thread's recording,
/// whereas a buffer handed to another thread could be written by its submission before
/// the dropping stage's own commands have run. Kept buffers count as held memory.
#[derive(Debug, Default)]
struct Scratch {
    open: usize,
    owner: Option<ThreadId>,
    /// Kept buffers by size, each with the order in which it was kept; no empty lists.
    free: HashMap<u64, Vec<(u64, wgpu::Buffer)>>,
    sequence: u64,
}

impl Scratch {
    fn keeping(&self) -> bool {
        self.open == 1 && self.owner == Some(std::thread::current().id())
    }

    fn keep(&mut self, buffer: wgpu::Buffer, bytes: u64) {
        self.sequence += 1;
        self.free.entry(bytes).or_default().push((self.sequence, buffer));
    }

    /// The most recently kept buffer of `bytes`, if any.
    fn take(&mut self, bytes: u64) -> Option<wgpu::Buffer> {
        let kept = self.free.get_mut(&bytes)?;
        let (_, buffer) = kept.pop()?;
        if kept.is_empty() {
            self.free.remove(&bytes);
        }
        Some(buffer)
    }

    /// Frees the buffer kept longest ago and returns its size; None when none is kept.
    /// Each size's list is in the order kept, so its first buffer is its oldest.
    fn evict_oldest(&mut self) -> Option<u64> {
        let bytes = self.free.iter().min_by_key(|(_, kept)| kept[0].0).map(|(bytes, _)| *bytes)?;
        let kept = self.free.get_mut(&bytes).expect("a kept size");
        kept.remove(0);
        if kept.is_empty() {
            self.free.remove(&bytes);
        }
        Some(bytes)
    }
}

impl MemoryTracker {
    /// Counts a new allocation of `bytes`, first freeing kept scratch buffers, oldest
    /// first, until it fits under the peak so far. The total held (kept buffers count)
    /// then grows only once nothing is kept, to the live tensors and the new one, as
    /// freeing every kept buffer at once would give there: keeping never raises the
    /// peak, and buffers of other sizes stay kept where there is room, for the next
    /// requests of their sizes (freeing all of them at every miss also gave up buffers
    /// that later requests then allocated, and wgpu zeroed, afresh).
    fn allocate(&self, bytes: u64) {
        {
            let mut scratch = self.scratch();
            while self.current.load(Ordering::Relaxed) + bytes > self.peak.load(Ordering::Relaxed) {
                match scratch.evict_oldest() {
                    Some(freed) => self.release(freed),
                    None => break,
                }
            }
        }
        let now = self.current.fetch_add(bytes, Ordering::Relaxed) + bytes;
        self.peak.fetch_max(now, Ordering::Relaxed);
    }

    fn release(&self, bytes: u64) {
        self.current.fetch_sub(bytes, Ordering::Relaxed);
    }

    fn scratch(&self) -> std::sync::MutexGuard<'_, Scratch> {
        self.scratch.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The most recently kept buffer of `bytes` (its bytes stay counted), on the thread
    /// of the one open schedule; else none, and the caller allocates.
    fn reuse(&self, bytes: u64) -> Option<wgpu::Buffer> {
        let mut scratch = self.scratch();
        match scratch.keeping() {
            true => scratch.take(bytes),
            false => None,
        }
    }

    /// Keeps a dropped scratch buffer where reuse is safe; releases it otherwise.
    fn recycle(&self, buffer: &wgpu::Buffer, bytes: u64) {
        let mut scratch = self.scratch();
        if scratch.keeping() {
            scratch.keep(buffer.clone(), bytes);
        } else {
            drop(scratch);
            self.release(bytes);
        }
    }

    /// Frees every kept buffer.
    fn release_scratch(&self) {
        let free = std::mem::take(&mut self.scratch().free);
        for (bytes, buffers) in free {
            self.release(bytes * buffers.len() as u64);
        }
    }

    pub(crate) fn open_schedule(&self) {
        {
            let mut scratch = self.scratch();
            scratch.open += 1;
            scratch.owner = (scratch.open == 1).then(|| std::thread::current().id());
        }
        self.release_scratch();
    }

    pub(crate) fn close_schedule(&self) {
        {
            let mut scratch = self.scratch();
            scratch.open = scratch.open.saturating_sub(1);
            if scratch.open == 0 {
                scratch.owner = None;
            }
        }
        self.release_scratch();
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryStats {
    pub current: u64,
    pub peak: u64,
}

/// A named storage buffer that fits in one binding.
pub struct Tensor {
    pub buffer: wgpu::Buffer,
    pub bytes: u64,
    pub name: String,
    tracker: Arc<MemoryTracker>,
    /// A scratch tensor: its buffer may serve the next scratch tensor of its size.
    scratch: bool,
}

impl Drop for Tensor {
    fn drop(&mut self) {
        if self.scratch {
            self.tracker.recycle(&self.buffer, self.bytes);
        } else {
            self.tracker.release(self.bytes);
        }
    }
}

impl Tensor {
    pub fn binding(&self) -> wgpu::BindingResource<'_> {
        self.buffer.as_entire_binding()
    }
}

/// A named read-only 2D texture (or texture array: [`Gpu::texel_array_from_pages`]) of
/// rgba32float texels (4 f32 each), `height` rows of `width` texels (per layer): data
/// that kernels fetch with `textureLoad`. On lavapipe a texel fetch
/// is one vector load per lane, where a storage-buffer load of the same vec4 is a loop
/// over the lanes with a bounds check per component.
pub struct Texels {
    pub texture: wgpu::Texture,
    pub view: wgpu::TextureView,
    pub width: u32,
    pub height: u32,
    pub bytes: u64,
    pub name: String,
    tracker: Arc<MemoryTracker>,
}

impl Drop for Texels {
    fn drop(&mut self) {
        self.tracker.release(self.bytes);
    }
}

impl Texels {
    pub fn binding(&self) -> wgpu::BindingResource<'_> {
        wgpu::BindingResource::TextureView(&self.view)
    }
}

/// A tensor split along its outermost axis into pages that each fit one binding, for
/// data (such as all views' feature maps) that can exceed the adapter's limit while
/// every kernel still needs all of it at once.
pub struct PagedTensor {
    pub pages: Vec<Tensor>,
    /// Items of the outer axis (views) per page; the last page may hold fewer.
    pub items_per_page: usize,
}

/// A read-only rgba32float texture of `layers` layers, filled by uploads or copies.
fn texel_descriptor(
    name: &str,
    width: u32,
    height: u32,
    layers: u32,
    usage: wgpu::TextureUsages,
) -> wgpu::TextureDescriptor<'_> {
    wgpu::TextureDescriptor {
        label: Some(name),
        size: wgpu::Extent3d { width, height, depth_or_array_layers: layers },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba32Float,
        usage,
        view_formats: &[],
    }
}

/// Layered texels are sampled (the global cost volume's features).
const UPLOADED_TEXEL_LAYERS: wgpu::TextureUsages =
    wgpu::TextureUsages::TEXTURE_BINDING.union(wgpu::TextureUsages::COPY_DST);
/// 2D texels are read as read-only storage textures: the subgroup matmul's and
/// convolution's weights (matmul_subgroups.wgsl says why).
const UPLOADED_TEXELS: wgpu::TextureUsages =
    wgpu::TextureUsages::STORAGE_BINDING.union(wgpu::TextureUsages::COPY_DST);

const STORAGE: wgpu::BufferUsages =
    wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_SRC).union(wgpu::BufferUsages::COPY_DST);

impl Gpu {
    /// The most bytes one tensor may hold: what one storage binding and one buffer allow.
    pub fn binding_limit(&self) -> u64 {
        self.report.max_storage_binding.min(self.report.max_buffer_size)
    }

    fn check_size(&self, name: &str, bytes: u64) -> Result<(), GpuError> {
        let limit = self.binding_limit();
        if bytes > limit {
            return Err(GpuError::TensorTooLarge { name: name.to_string(), bytes, limit });
        }
        Ok(())
    }

    fn track(&self, name: &str, buffer: wgpu::Buffer, bytes: u64) -> Tensor {
        self.memory.allocate(bytes);
        Tensor { buffer, bytes, name: name.to_string(), tracker: self.memory.clone(), scratch: false }
    }

    /// `bytes` rounded up to 4 (at least 4), refused past the binding limit.
    fn storage_size(&self, name: &str, bytes: u64) -> Result<u64, GpuError> {
        let bytes = bytes.max(4).div_ceil(4) * 4;
        self.check_size(name, bytes)?;
        Ok(bytes)
    }

    /// A new storage buffer, zeroed by wgpu on first use.
    fn storage_buffer(&self, name: &str, bytes: u64) -> Result<wgpu::Buffer, GpuError> {
        self.checked(name, || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(name),
                size: bytes,
                usage: STORAGE,
                mapped_at_creation: false,
            })
        })
    }

    /// A zero-initialised storage tensor of `bytes` (rounded up to 4; at least 4).
    pub fn zeros(&self, name: &str, bytes: u64) -> Result<Tensor, GpuError> {
        let bytes = self.storage_size(name, bytes)?;
        let buffer = self.storage_buffer(name, bytes)?;
        Ok(self.track(name, buffer, bytes))
    }

    /// A storage tensor of `bytes` (rounded up to 4; at least 4) whose contents are
    /// unspecified: for the output of a kernel that writes all of it. On the thread of
    /// the one open [`crate::Schedule`] it takes the buffer of a dropped scratch tensor
    /// of the same size where there is one; where there is none, a new one is made, and
    /// kept buffers are freed, oldest first, as far as the peak needs. A fresh buffer
    /// costs wgpu's zeroing and the driver's page faults, outside any dispatch: 7% of an
    /// 8-view network forward on lavapipe when every output was fresh (`cargo xtask
    /// bench-network --kernel-profile`, time outside dispatches).
    pub fn scratch(&self, name: &str, bytes: u64) -> Result<Tensor, GpuError> {
        let bytes = self.storage_size(name, bytes)?;
        let buffer = match self.memory.reuse(bytes) {
            Some(buffer) => buffer,
            None => {
                let buffer = self.storage_buffer(name, bytes)?;
                self.memory.allocate(bytes);
                buffer
            }
        };
        Ok(Tensor { buffer, bytes, name: name.to_string(), tracker: self.memory.clone(), scratch: true })
    }

    /// A storage tensor holding `data`.
    pub fn upload<T: bytemuck::Pod>(&self, name: &str, data: &[T]) -> Result<Tensor, GpuError> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if bytes.is_empty() {
            return self.zeros(name, 4);
        }
        self.check_size(name, bytes.len() as u64)?;
        let buffer = self.checked(name, || self.buffer_holding(name, bytes, STORAGE))?;
        Ok(self.track(name, buffer, bytes.len() as u64))
    }

    /// A buffer of `usage` holding `bytes` (padded with zeros to a multiple of 4),
    /// written through the queue rather than mapped at creation: wgpu's
    /// `create_buffer_init` panics where the device is lost between making the buffer
    /// and mapping it (a device destroyed mid-run), while a queue write into the invalid
    /// buffer is an error that the error scopes and the lost-device check report.
    fn buffer_holding(&self, name: &str, bytes: &[u8], usage: wgpu::BufferUsages) -> wgpu::Buffer {
        let size = (bytes.len() as u64).div_ceil(wgpu::COPY_BUFFER_ALIGNMENT) * wgpu::COPY_BUFFER_ALIGNMENT;
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(name),
            size,
            usage: usage | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        match size == bytes.len() as u64 {
            true => self.queue.write_buffer(&buffer, 0, bytes),
            false => {
                let mut padded = bytes.to_vec();
                padded.resize(size as usize, 0);
                self.queue.write_buffer(&buffer, 0, &padded);
            }
        }
        buffer
    }

    /// Whether a texture of `width` x `height` texels can be made on this device.
    pub fn texels_fit(&self, width: u32, height: u32) -> bool {
        (1..=self.report.max_texture_side).contains(&width)
            && (1..=self.report.max_texture_side).contains(&height)
    }

    /// `data` (row-major, `height` rows of `4·width` f32) as rgba32float texels, which
    /// kernels read as a read-only storage texture. Panics unless `data`
    /// holds exactly that many values (a program error); refuses a side beyond the
    /// device's limit ([`Gpu::texels_fit`]) with `TensorTooLarge`.
    pub fn upload_texels(
        &self,
        name: &str,
        data: &[f32],
        width: u32,
        height: u32,
    ) -> Result<Texels, GpuError> {
        assert_eq!(data.len() as u64, 4 * width as u64 * height as u64, "{name}: texel data");
        let bytes = self.check_texels(name, width, height)?;
        let texture = self.checked(name, || {
            self.device.create_texture_with_data(
                &self.queue,
                &texel_descriptor(name, width, height, 1, UPLOADED_TEXELS),
                wgpu::util::TextureDataOrder::LayerMajor,
                bytemuck::cast_slice(data),
            )
        })?;
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        Ok(self.tracked_texels(name, texture, view, width, height, bytes))
    }

    /// Whether a texture array of `layers` layers of `width` x `height` texels fits the device.
    pub fn texel_layers_fit(&self, width: u32, height: u32, layers: u32) -> bool {
        self.texels_fit(width, height) && (1..=self.report.max_texture_layers).contains(&layers)
    }

    /// The pages of `paged` (`layers` items in all, each `height` rows of `width`
    /// rgba32float texels as they lie in memory) copied into one texture array, layer i
    /// holding item i. The copy is submitted here, after whatever was submitted before
    /// it. Refuses a shape beyond the device's limits ([`Gpu::texel_layers_fit`]) with
    /// `TensorTooLarge`; `width` must make a row a whole multiple of 256 bytes, as
    /// buffer-to-texture copies require (a program error otherwise).
    pub fn texel_array_from_pages(
        &self,
        name: &str,
        paged: &PagedTensor,
        width: u32,
        height: u32,
        layers: u32,
    ) -> Result<Texels, GpuError> {
        let row_bytes = 16 * width;
        assert!(row_bytes.is_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT), "{name}: {width} texels a row");
        let layer_bytes = row_bytes as u64 * height as u64;
        let bytes = layer_bytes * layers as u64;
        if !self.texel_layers_fit(width, height, layers) {
            let side = self.report.max_texture_side as u64;
            let limit = 16 * side * side * self.report.max_texture_layers as u64;
            return Err(GpuError::TensorTooLarge { name: name.to_string(), bytes, limit });
        }
        let texture = self.checked(name, || {
            let texture = self.device.create_texture(&texel_descriptor(
                name,
                width,
                height,
                layers,
                UPLOADED_TEXEL_LAYERS,
            ));
            let mut encoder =
                self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(name) });
            let mut first = 0;
            for page in &paged.pages {
                let count = (page.bytes / layer_bytes).min((layers - first) as u64) as u32;
                encoder.copy_buffer_to_texture(
                    wgpu::TexelCopyBufferInfo {
                        buffer: &page.buffer,
                        layout: wgpu::TexelCopyBufferLayout {
                            offset: 0,
                            bytes_per_row: Some(row_bytes),
                            rows_per_image: Some(height),
                        },
                    },
                    wgpu::TexelCopyTextureInfo {
                        texture: &texture,
                        mip_level: 0,
                        origin: wgpu::Origin3d { x: 0, y: 0, z: first },
                        aspect: wgpu::TextureAspect::All,
                    },
                    wgpu::Extent3d { width, height, depth_or_array_layers: count },
                );
                first += count;
            }
            assert_eq!(first, layers, "{name}: the pages hold {first} of {layers} layers");
            self.queue.submit([encoder.finish()]);
            texture
        })?;
        let view = texture.create_view(&wgpu::TextureViewDescriptor {
            dimension: Some(wgpu::TextureViewDimension::D2Array),
            ..Default::default()
        });
        Ok(self.tracked_texels(name, texture, view, width, height, bytes))
    }

    /// The bytes of a `width` x `height` texture of rgba32float texels, or `TensorTooLarge`
    /// where a side exceeds the device's limit.
    fn check_texels(&self, name: &str, width: u32, height: u32) -> Result<u64, GpuError> {
        let bytes = 16 * width as u64 * height as u64;
        if !self.texels_fit(width, height) {
            let side = self.report.max_texture_side as u64;
            return Err(GpuError::TensorTooLarge { name: name.to_string(), bytes, limit: 16 * side * side });
        }
        Ok(bytes)
    }

    /// An uninitialised `width` x `height` rgba32float texture that kernels write as a
    /// storage texture and later ones read as texels: for data copied into texels on the
    /// device. Refuses a side beyond the device's limit like [`Gpu::upload_texels`].
    pub fn storage_texels(&self, name: &str, width: u32, height: u32) -> Result<Texels, GpuError> {
        let bytes = self.check_texels(name, width, height)?;
        let usage = wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::STORAGE_BINDING;
        let texture = self
            .checked(name, || self.device.create_texture(&texel_descriptor(name, width, height, 1, usage)))?;
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        Ok(self.tracked_texels(name, texture, view, width, height, bytes))
    }

    fn tracked_texels(
        &self,
        name: &str,
        texture: wgpu::Texture,
        view: wgpu::TextureView,
        width: u32,
        height: u32,
        bytes: u64,
    ) -> Texels {
        self.memory.allocate(bytes);
        Texels { texture, view, width, height, bytes, name: name.to_string(), tracker: self.memory.clone() }
    }

    /// Uploads `data` (`items` equal parts along the outer axis) as pages of whole items
    /// that each fit one binding.
    pub fn upload_paged<T: bytemuck::Pod>(
        &self,
        name: &str,
        data: &[T],
        items: usize,
        max_pages: usize,
    ) -> Result<PagedTensor, GpuError> {
        let item_bytes = (std::mem::size_of_val(data) / items.max(1)) as u64;
        let per_page = self.items_per_binding(item_bytes).min(items.max(1));
        if per_page == 0 || items.div_ceil(per_page) > max_pages {
            let limit = self.report.max_storage_binding * max_pages as u64;
            return Err(GpuError::TensorTooLarge {
                name: name.to_string(),
                bytes: item_bytes * items as u64,
                limit,
            });
        }
        let per_item = data.len() / items.max(1);
        let pages = data
            .chunks(per_item * per_page)
            .enumerate()
            .map(|(i, chunk)| self.upload(&format!("{name}[page {i}]"), chunk))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(PagedTensor { pages, items_per_page: per_page })
    }

    /// How many items of `item_bytes` fit in one binding.
    pub fn items_per_binding(&self, item_bytes: u64) -> usize {
        (self.binding_limit() / item_bytes.max(1)) as usize
    }

    /// Consecutive ranges of `items` (views or token rows), each as long as fits one
    /// binding for a tensor of `item_bytes` per item: the chunks of a stage whose tensor
    /// `name` would not fit whole. Refuses `name` when one item alone does not fit.
    pub fn chunks(&self, name: &str, items: u32, item_bytes: u64) -> Result<Vec<Range<u32>>, GpuError> {
        let per_chunk = self.items_per_binding(item_bytes).min(items.max(1) as usize) as u32;
        if per_chunk == 0 {
            return Err(GpuError::TensorTooLarge {
                name: name.to_string(),
                bytes: item_bytes,
                limit: self.binding_limit(),
            });
        }
        Ok((0..items)
            .step_by(per_chunk as usize)
            .map(|first| first..(first + per_chunk).min(items))
            .collect())
    }

    /// A uniform buffer holding `value` (not counted: a few bytes each).
    pub fn uniform<T: bytemuck::Pod>(&self, name: &str, value: &T) -> wgpu::Buffer {
        self.buffer_holding(name, bytemuck::bytes_of(value), wgpu::BufferUsages::UNIFORM)
    }

    /// Copies a tensor back to the host (waits for all submitted work).
    pub fn read<T: bytemuck::Pod>(&self, tensor: &Tensor) -> Result<Vec<T>, GpuError> {
        self.read_range(tensor, 0, tensor.bytes)
    }

    /// Copies `bytes` bytes from `offset` of a tensor back to the host.
    pub fn read_range<T: bytemuck::Pod>(
        &self,
        tensor: &Tensor,
        offset: u64,
        bytes: u64,
    ) -> Result<Vec<T>, GpuError> {
        let fail = |message: String| GpuError::Readback { name: tensor.name.clone(), message };
        let staging = self.checked(&tensor.name, || {
            let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: bytes,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let mut encoder = self.device.create_command_encoder(&Default::default());
            encoder.copy_buffer_to_buffer(&tensor.buffer, offset, &staging, 0, bytes);
            self.queue.submit([encoder.finish()]);
            staging
        })?;
        let (sender, receiver) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = sender.send(r);
        });
        self.wait()?;
        receiver.recv().map_err(|e| fail(e.to_string()))?.map_err(|e| fail(e.to_string()))?;
        let view = staging.get_mapped_range(..).map_err(|e| fail(e.to_string()))?;
        let out = bytemuck::cast_slice::<u8, T>(&view).to_vec();
        drop(view);
        staging.unmap();
        Ok(out)
    }

    pub fn memory(&self) -> MemoryStats {
        MemoryStats {
            current: self.memory.current.load(Ordering::Relaxed),
            peak: self.memory.peak.load(Ordering::Relaxed),
        }
    }

    /// Starts a new peak measurement from what is allocated now.
    pub fn reset_peak_memory(&self) {
        self.memory.peak.store(self.memory.current.load(Ordering::Relaxed), Ordering::Relaxed);
    }
}
