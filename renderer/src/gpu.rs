//! Getting a device, kept apart from doing GPU work so that every test and tool passes its own.

/// A device, its queue and what it is.
#[derive(Debug)]
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
}

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no GPU adapter found ({0}). On Debian/Ubuntu install Mesa's CPU Vulkan driver (lavapipe): \
         `apt-get install mesa-vulkan-drivers` (bookworm-backports has Mesa 25, which is faster)"
    )]
    NoAdapter(String),
    #[error("the adapter '{adapter}' refused a device: {source}")]
    Device {
        adapter: String,
        #[source]
        source: wgpu::RequestDeviceError,
    },
}

impl Gpu {
    /// The first adapter of the preferred kind (a real GPU over a CPU one), with its own limits.
    ///
    /// `GRIDLIGHT_ADAPTER` picks an adapter whose name contains the given text (e.g. `llvmpipe`).
    pub fn new() -> Result<Gpu, GpuError> {
        // WGPU_BACKEND (e.g. `vulkan`) chooses the backends, as in every wgpu program; GL is left out
        // by default because compute through EGL adds nothing but start-up noise on headless machines.
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        if std::env::var_os("WGPU_BACKEND").is_none() {
            desc.backends = wgpu::Backends::PRIMARY;
        }
        let desc_backends = desc.backends;
        let instance = wgpu::Instance::new(desc);
        let wanted = std::env::var("GRIDLIGHT_ADAPTER")
            .ok()
            .map(|s| s.to_lowercase());
        let adapters = pollster::block_on(instance.enumerate_adapters(desc_backends));
        let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        };
        let mut candidates: Vec<wgpu::Adapter> = adapters
            .into_iter()
            .filter(|a| {
                wanted
                    .as_ref()
                    .is_none_or(|w| a.get_info().name.to_lowercase().contains(w))
            })
            .collect();
        candidates.sort_by_key(rank);
        let adapter = candidates.into_iter().next().ok_or_else(|| {
            GpuError::NoAdapter(match &wanted {
                Some(w) => format!("none named like '{w}' (GRIDLIGHT_ADAPTER)"),
                None => "no Vulkan, Metal or DX12 adapter".to_owned(),
            })
        })?;
        let info = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("gridlight"),
            required_features: adapter.features() & wgpu::Features::TIMESTAMP_QUERY,
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|source| GpuError::Device {
            adapter: info.name.clone(),
            source,
        })?;
        Ok(Gpu {
            device,
            queue,
            info,
        })
    }

    /// "name (backend, driver)" for logs and test output.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {} {})",
            self.info.name, self.info.backend, self.info.driver, self.info.driver_info
        )
    }
}
