"""The scene file's schema: pydantic v2 models of every TOML section (docs/scenes.md).

Units are SI: metres, seconds, kilograms, pascals, degrees for angles. Every section refuses
unknown keys and names the closest known one."""

from __future__ import annotations

import difflib
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from frepd.geometry.generate import MAX_AMPLITUDE, MAX_PER_PATCH
from frepd.render.output import IMAGE_SIDE_RULE, MAX_IMAGE_SIDE
from frepd.solvers.pd import METHODS, SolverOptions

Vec3 = tuple[float, float, float]
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


def _image_side(value: int) -> int:
    if not 1 <= value <= MAX_IMAGE_SIDE:
        raise ValueError(f"{IMAGE_SIDE_RULE}, got {value}")
    return value


ImageSide = Annotated[int, AfterValidator(_image_side)]


class Section(BaseModel):
    """A TOML table: unknown keys are errors that suggest the closest known key."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data):
        if isinstance(data, dict):
            known = sorted(cls.model_fields)
            for key in data:
                if key not in cls.model_fields:
                    close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.5)
                    hint = f"did you mean '{close[0]}'?" if close else f"known keys: {', '.join(known)}"
                    raise PydanticCustomError("unknown_key", "unknown key '{key}'; {hint}", {"key": key, "hint": hint})
        return data


class Simulation(Section):
    """[simulation]: frame rate, time step, length, gravity, damping, device and precision of the run."""

    fps: Positive = Field(30.0, description="Frames per second of the output (1/s).")
    substeps: int = Field(2, gt=0, description="PD steps per frame; the time step is 1 / (fps · substeps) s.")
    dt: Positive | None = Field(None, description="Time step (s); instead of substeps, 1 / (fps · dt) must be whole.")
    frames: int = Field(90, gt=0, description="Frames to write, the initial state included.")
    gravity: Vec3 = Field((0.0, -9.81, 0.0), description="Gravity (m/s²).")
    damping: NonNegative = Field(0.5, description="Velocity damping rate (1/s): v ← v·exp(-damping·dt).")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="Where to simulate; auto = CUDA if present.")
    precision: Literal["float32", "float64"] = Field("float32", description="Floating-point precision.")

    @model_validator(mode="after")
    def _time_step(self):
        if self.dt is not None:
            steps = 1.0 / (self.fps * self.dt)
            if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
                raise ValueError(f"dt = {self.dt} s does not divide a frame of 1/{self.fps} s into whole steps; "
                                 "choose dt = 1 / (fps · substeps)")
            self.substeps = int(round(steps))
        return self

    @property
    def step_dt(self) -> float:
        """The PD time step (s)."""
        return 1.0 / (self.fps * self.substeps)


class Solver(Section):
    """[solver]: the global-step method and its iteration, acceleration and convergence settings."""

    method: Literal[METHODS] = Field("chebyshev", description="Global step.")
    iterations: int | None = Field(None, gt=0, description="Local/global iterations per step (none of iterations, "
                                   "tolerance, max_iterations: up to 256, stopping at the tolerance 1e-3).")
    rho: Literal["auto"] | Annotated[float, Field(ge=0, lt=1)] = Field(
        "auto", description="Chebyshev spectral radius estimate ρ in [0, 1), or auto (tuned once per run).")
    gamma: Literal["auto"] | Annotated[float, Field(gt=0, lt=2)] = Field(
        "auto", description="Under-relaxation γ in (0, 2), or auto.")
    delay: int = Field(10, ge=0, description="Plain iterations before the Chebyshev sequence starts.")
    guard: bool = Field(True, description="Restart a diverging Chebyshev sequence with a smaller ρ.")
    tolerance: Positive | None = Field(None, description="Stop a step early once the gradient ratio is below this "
                                                         "(solvers that support it).")
    max_iterations: int | None = Field(None, gt=0, description="Upper bound on iterations with a tolerance.")
    check_every: int = Field(8, gt=0, description="Iterations between convergence checks.")
    cg_iterations: int = Field(10, gt=0, description="CG iterations per global step of the cg method.")
    anderson: int = Field(0, ge=0, description="Window m of Anderson acceleration (0: off; see PDSolver).")

    def options(self) -> SolverOptions:
        """These settings as the solver's options (the fields not in a scene keep their defaults)."""
        return SolverOptions(**self.model_dump())


class Perturbations(Section):
    """Random free-form perturbations of a plain mesh's patches: how many, how large, which seed."""

    per_patch: int | None = Field(None, ge=0, le=MAX_PER_PATCH, description="Perturbations on every patch.")
    count: int | None = Field(None, ge=0, description=f"Total perturbations, spread evenly over the patches (at most "
                                                      f"{MAX_PER_PATCH} per patch).")
    amplitude: float = Field(0.3, ge=0, le=MAX_AMPLITUDE,
                             description="Amplitude relative to a perturbation's in-plane radius.")
    seed: int = Field(0, ge=0, lt=2**63, description="Random seed (the same seed gives the same object).")

    @model_validator(mode="after")
    def _one_count(self):
        if (self.per_patch is None) == (self.count is None):
            raise ValueError("give exactly one of 'per_patch' or 'count'")
        return self


class Transform(Section):
    """Placement of a source in the world, applied in field order: centre, size, scale, rotate, translate, bottom."""

    center: bool = Field(False, description="First move the bounding-box centre of the source to the origin.")
    size: Positive | None = Field(None, description="Then scale uniformly to this longest bounding-box side (m).")
    scale: Positive | Annotated[tuple[Positive, Positive, Positive], Field()] = Field(
        1.0, description="Then scale (a factor or one per axis).")
    rotate_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Then rotate about x, then y, then z (degrees).")
    translate: Vec3 = Field((0.0, 0.0, 0.0), description="Then translate (m).")
    bottom: float | None = Field(None, description="Finally shift along y so the lowest vertex is at this height (m).")


class Material(Section):
    """Elastic material: E and ν or a raw PD stiffness, density, shell thickness and bending, strain/volume limits."""

    youngs_modulus: Positive | None = Field(None, description="Young's modulus E (Pa).")
    poisson_ratio: Annotated[float, Field(gt=-1, lt=0.5)] = Field(0.3, description="Poisson ratio ν.")
    stiffness: Positive | None = Field(None, description="Raw PD stiffness s (Pa) instead of E and ν.")
    density: Positive = Field(1000.0, description="Density (kg/m³).")
    thickness: Positive = Field(0.01, description="Shell thickness (m).")
    bending_stiffness: NonNegative | None = Field(None, description="Shell bending modulus (N·m); default from E.")
    strain_limits: tuple[NonNegative, NonNegative] = Field((1.0, 1.0), description="Bounds of the singular values.")
    volume_limits: tuple[NonNegative, NonNegative] = Field((1.0, 1.0), description="Bounds of det G (volume).")

    @model_validator(mode="after")
    def _one_stiffness(self):
        if (self.youngs_modulus is None) == (self.stiffness is None):
            raise ValueError("give exactly one of 'youngs_modulus' or 'stiffness'")
        return self


class SphereRegion(Section):
    """A ball in world space: centre and radius (m)."""

    center: Vec3 = Field(description="Centre (m).")
    radius: Positive = Field(description="Radius (m).")


class Region(Section):
    """The vertices a pin or handle holds: those in a box or a sphere (world, m), or listed by index."""

    box: tuple[Vec3, Vec3] | None = Field(None, description="[[x0,y0,z0],[x1,y1,z1]] corners (m, world).")
    sphere: SphereRegion | None = Field(None, description="{center, radius} (m, world).")
    indices: list[Annotated[int, Field(ge=0)]] | None = Field(None, description="Vertex indices of the object.")

    @model_validator(mode="after")
    def _one_shape(self):
        if sum(v is not None for v in (self.box, self.sphere, self.indices)) != 1:
            raise ValueError("give exactly one of 'box', 'sphere' or 'indices'")
        return self


class Key(Section):
    """A keyframe of a handle or a moving collider: time (s), offset (m) and rotation (degrees) from the start."""

    t: NonNegative = Field(description="Time of the key (s).")
    translate: Vec3 = Field((0.0, 0.0, 0.0), description="Offset from the start position (m).")
    rotate_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Rotation about x, y, z (degrees) about the centre.")


def _increasing(keys: list[Key]) -> list[Key]:
    if any(b.t <= a.t for a, b in zip(keys, keys[1:], strict=False)):
        raise ValueError("key times 't' must increase")
    return keys


class Pin(Section):
    """[[objects.pins]]: vertices held at their rest positions for the whole run."""

    name: str = Field("pin", description="Shown in messages.")
    region: Region = Field(description="The pinned vertices.")


class Handle(Section):
    """[[objects.handles]]: vertices pulled by soft attachments (N/m) along a keyframed motion until release (s)."""

    name: str = Field("handle", description="Shown in messages.")
    region: Region = Field(description="The held vertices.")
    weight: Positive = Field(1.0e4, description="Attachment weight per vertex (N/m).")
    keys: list[Key] = Field(default_factory=list, description="Rigid motion about the region's centroid over time.")
    release: NonNegative | None = Field(None, description="Time (s) after which the handle lets go.")

    @model_validator(mode="after")
    def _keys(self):
        _increasing(self.keys)
        return self


class Object(Section):
    """[[objects]]: a deformable object: source, kind, perturbations, placement, material, velocity, pins, handles."""

    name: str | None = Field(None, pattern=r"^[A-Za-z0-9_][A-Za-z0-9_. -]*$", max_length=64,
                             description="Name (default: objectN); letters, digits, '_', '-', '.' and spaces: it "
                                         "names the run's objects/NAME.frep.")
    source: str = Field(description="A .frep, a surface mesh, a tet mesh (paths relative to the scene file), or a "
                                    "bundled object name.")
    kind: Literal["solid", "shell"] | None = Field(None, description="solid or shell (default: the .frep's kind, "
                                                                     "else solid).")
    perturbations: Perturbations | None = Field(None, description="Random free-form perturbations (plain meshes).")
    transform: Transform = Field(default_factory=Transform, description="Placement in the world.")
    material: Material = Field(description="Elastic material.")
    velocity: Vec3 = Field((0.0, 0.0, 0.0), description="Initial velocity (m/s).")
    pins: list[Pin] = Field(default_factory=list, description="Hard pins (held at rest).")
    handles: list[Handle] = Field(default_factory=list, description="Keyframed soft handles.")
    contact: bool = Field(True, description="Touch the other objects (with [contact] enabled).")
    self_contact: bool = Field(True, description="Touch itself (with [contact] self_contact).")


class ColliderBase(Section):
    """What every collider has: its Coulomb friction coefficient."""

    friction: NonNegative = Field(0.5, description="Coulomb friction coefficient.")


class Ground(ColliderBase):
    """A static ground plane: its height (m) along its upward normal."""

    kind: Literal["ground"]
    height: float = Field(0.0, description="Plane offset along the normal (m).")
    normal: Vec3 = Field((0.0, 1.0, 0.0), description="Upward normal.")


class Moving(ColliderBase):
    """What the rigid colliders share: centre (m) and orientation (degrees) at t = 0, and keyframed motion."""

    center: Vec3 = Field(description="Centre at t = 0 (m).")
    rotate_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Orientation at t = 0, about x, y, z (degrees).")
    keys: list[Key] = Field(default_factory=list, description="Motion (offset and rotation from t = 0) over time.")

    @model_validator(mode="after")
    def _keys(self):
        _increasing(self.keys)
        return self


class Sphere(Moving):
    """A rigid sphere collider: its radius (m)."""

    kind: Literal["sphere"]
    radius: Positive = Field(description="Radius (m).")


class Box(Moving):
    """A rigid box collider: its half extents (m) along its local axes."""

    kind: Literal["box"]
    half_extents: tuple[Positive, Positive, Positive] = Field(description="Half sizes along local x, y, z (m).")


class Capsule(Moving):
    """A rigid capsule collider: radius (m) and half length of its axis segment along local y (m)."""

    kind: Literal["capsule"]
    radius: Positive = Field(description="Radius (m).")
    half_height: Positive = Field(description="Half length of the axis segment, along local y (m).")


class MeshCollider(ColliderBase):
    """A static collider from a closed surface mesh file, placed by a transform."""

    kind: Literal["mesh"]
    source: str = Field(description="A closed surface mesh (relative to the scene file); static.")
    transform: Transform = Field(default_factory=Transform, description="Placement in the world.")


Collider = Annotated[Ground | Sphere | Box | Capsule | MeshCollider, Field(discriminator="kind")]
COLLIDER_KINDS = ("ground", "sphere", "box", "capsule", "mesh")


class CameraSection(Section):
    """[camera]: eye and target (m) or automatic framing along a direction, up vector, vertical fov (degrees)."""

    eye: Vec3 | None = Field(None, description="Camera position (m); without it the camera frames the scene.")
    target: Vec3 | None = Field(None, description="Point looked at (m).")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="Up direction.")
    fov: Annotated[float, Field(ge=1, le=170)] = Field(40.0, description="Vertical field of view (degrees).")
    direction: Vec3 = Field((-0.7, 0.5, -1.0), description="Automatic framing: direction from the scene to the eye.")

    @model_validator(mode="after")
    def _both(self):
        if (self.eye is None) != (self.target is None):
            raise ValueError("give both 'eye' and 'target', or neither for automatic framing")
        return self


class Render(Section):
    """[render]: image size (pixels), exact or tessellated-mesh rendering, and the frames of the video."""

    width: ImageSide = Field(480, description="Image width (pixels; odd sizes are fine).")
    height: ImageSide = Field(360, description="Image height (pixels).")
    mode: Literal["exact", "mesh"] = Field("exact", description="Exact ray casting or the tessellated mesh.")
    level: int = Field(3, ge=1, le=16, description="Tessellation level of the mesh mode.")
    every: int = Field(1, ge=1, description="Render every N-th frame into the video.")


class MeshOutput(Section):
    """[output.meshes]: tessellated meshes written every N-th frame: file format and tessellation level."""

    every: int = Field(1, ge=1, description="Write every N-th frame.")
    format: Literal["obj", "ply", "glb"] = Field("obj", description="File type.")
    level: int = Field(3, ge=1, le=16, description="Tessellation level (L² triangles per patch).")


class Output(Section):
    """[output]: what a run writes: video, PNG frames, meshes, USD and checkpoints."""

    video: bool = Field(True, description="Write video.mp4.")
    frames: int = Field(0, ge=0, description="Write frames/frame_XXXX.png every N-th frame and the last (0 = none).")
    meshes: MeshOutput | None = Field(None, description="Write meshes/frame_XXXX_NAME.EXT.")
    usd: bool = Field(False, description="Write scene.usda, every frame time-sampled.")
    usd_level: int = Field(2, ge=1, le=16, description="Tessellation level of the USD.")
    checkpoint_every: int = Field(30, ge=0, description="Write a checkpoint every N frames (0 = none).")


class Contact(Section):
    """[contact]: contact between the objects and within each (the colliders always act)."""

    enabled: bool = Field(True, description="Objects touch each other (each object's contact too).")
    self_contact: bool = Field(True, description="Objects touch themselves (each object's self_contact too).")
    friction: NonNegative = Field(0.3, description="Coulomb friction coefficient between objects.")
    thickness: NonNegative = Field(2.0e-4, description="Gap kept between two drawn surfaces (m).")
    margin: Positive = Field(6.0e-4, description="Beyond the gap, where the contact force starts (m).")
    stiffness: Positive = Field(2.0, description="Contact weight in Jacobi diagonals of the two sides in series.")
    capacity: int = Field(32, ge=1, le=1024, description="Candidate pairs kept per surface primitive.")

    def settings(self):
        """The physics ContactSettings of this section."""
        from frepd.physics.surface_contact import ContactSettings

        return ContactSettings(**self.model_dump())


class Scene(Section):
    """A scene file: description, simulation, solver, objects, colliders, contact, camera, render and output
    sections."""

    description: str = Field("", description="One line shown by frepd run --list.")
    simulation: Simulation = Field(default_factory=Simulation)
    solver: Solver = Field(default_factory=Solver)
    objects: list[Object] = Field(min_length=1, description="The deformable objects.")
    colliders: list[Collider] = Field(default_factory=list, description="What the objects meet.")
    contact: Contact = Field(default_factory=Contact)
    camera: CameraSection = Field(default_factory=CameraSection)
    render: Render = Field(default_factory=Render)
    output: Output = Field(default_factory=Output)

    # Set by load_scene: where the scene came from, and where its relative paths resolve.
    _path: object = None
    _base_dir: object = None

    @model_validator(mode="after")
    def _names(self):
        names = [o.name or f"object{i}" for i, o in enumerate(self.objects)]
        for i, o in enumerate(self.objects):
            o.name = names[i]
        if len(set(names)) != len(names):
            raise ValueError(f"object names must be unique, got {names}")
        return self

    @property
    def path(self):
        """The scene file (Path), or None for a scene built in memory."""
        return self._path

    @property
    def base_dir(self):
        """The folder relative paths of the scene resolve against (Path)."""
        return self._base_dir
