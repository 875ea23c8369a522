"""Synthetic tooth-like specimens with known alignments: the demo input and a known-answer test.

Three fixed "species" of lower-molar-like crowns are defined in a template
frame (millimetres; ``x`` mesio-distal, ``y`` bucco-lingual, ``z`` occlusal).
Each specimen is its species' crown with small individual variation of the
shape parameters, Gaussian vertex noise, and a random placement

.. math:: x_{\\mathrm{disk}} = s \\, M \\, v_{\\mathrm{template}} + t ,

with ``M`` orthogonal (a uniformly random rotation, times the bucco-lingual
mirror ``diag(1, -1, 1)`` for reflected specimens, i.e. the antimere), ``s`` a
scale and ``t`` a translation. The placement of every specimen is written to
``truth.json`` beside the meshes.

Geometry of one crown
---------------------
The crown is a closed genus-0 triangle surface on a polar grid of
``n_theta`` angles ``theta_k = 2 pi k / n_theta`` around the ``z`` axis:

* outline ``r(theta) = rho_n(theta; a, b) (1 + sum_m c_m cos(m theta - phi_m))``,
  a superellipse ``(|cos/a|^n + |sin/b|^n)^(-1/n)`` of half-length ``a`` and
  half-width ``b`` with low-order lobes ``m = 1, 2, 3`` that make it
  asymmetric;
* occlusal surface: the height field over the outline domain
  ``h(x, y) = H - e rho^6 + g . (x, y) + sum_j A_j exp(-|(x, y) - c_j|^2 / (2 w_j^2))
  - D exp(-|(x, y) - c_b|^2 / (2 w_b^2))``, with ``rho`` the normalised polar
  radius (0 at the centre, 1 on the outline), Gaussian cusps ``j`` of unequal
  heights at species-specific places, a basin ``D``, rim rounding ``e`` and a
  tilt ``g``;
* side wall and root stub: rings at radius ``f(t) r(theta)`` with the
  profile ``f`` bulging slightly below the rim and narrowing to the cervix
  (``z = 0``) and the root stub (``z = -root_height``), whose rings shift
  sideways in proportion to depth (a leaning root);
* a slightly domed base closing the root stub.

Rings are joined by quads split into two triangles, the two poles by fans;
faces are oriented outwards. Every specimen of every species uses the same
grid, so grid vertex ``i`` is the same parametric point on every crown
(:attr:`SyntheticSpecimen.grid_index` gives each file vertex's grid index,
since files store vertices in a shuffled order, as real scans have no
consistent vertex order).

Unequal cusps, odd outline lobes, the tilt and the leaning root leave no
crown with a mirror or rotational symmetry (tests measure the distance of
each template from its mirror images and half-turns), so every pair of
specimens of one species has one true alignment.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from morphoalign.errors import MorphoalignError

#: Name of the ground-truth file written beside the meshes.
TRUTH_FILE = "truth.json"

#: Reflection applied (before the rotation) to reflected specimens: the
#: bucco-lingual mirror, which turns a left molar into a right one.
MIRROR = np.diag([1.0, -1.0, 1.0])

CONVENTION = (
    "vertex_on_disk = scale * (orthogonal @ vertex_template) + translation, where vertex_template "
    "is the specimen's vertex (with its individual variation and noise) in its species' template "
    "frame in millimetres; orthogonal = rotation @ diag(1, -1, 1) when reflected, else rotation"
)


@dataclass(frozen=True)
class Cusp:
    """A Gaussian bump ``height * exp(-|p - (x, y)|^2 / (2 width^2))`` on the occlusal surface (mm)."""

    x: float
    y: float
    height: float
    width: float


@dataclass(frozen=True)
class CrownShape:
    """Parameters of one crown in the template frame (millimetres).

    Attributes
    ----------
    half_length, half_width : float
        Superellipse half-axes ``a`` (along ``x``) and ``b`` (along ``y``).
    squareness : float
        Superellipse exponent ``n`` (2 = ellipse, larger = more rectangular).
    lobes : tuple of (amplitude, order, phase)
        Outline modulation ``1 + sum amplitude * cos(order * theta - phase)``.
    cusps : tuple of Cusp
    basin : Cusp
        Subtracted from the occlusal surface (its ``height`` is the depth).
    crown_height : float
        ``H``: occlusal level above the cervix before cusps, basin and rounding.
    rim_rounding : float
        ``e``: how far the occlusal surface drops towards the outline.
    root_height : float
        Depth of the root stub below the cervix.
    tilt : (float, float)
        Slopes ``(dz/dx, dz/dy)`` of the occlusal surface (lower molars are
        higher lingually).
    root_offset : (float, float)
        ``(x, y)`` shift of the bottom of the root stub (mm), growing
        linearly from the cervix (roots lean).
    """

    half_length: float
    half_width: float
    squareness: float
    lobes: tuple[tuple[float, int, float], ...]
    cusps: tuple[Cusp, ...]
    basin: Cusp
    crown_height: float
    rim_rounding: float = 0.8
    root_height: float = 3.0
    tilt: tuple[float, float] = (0.0, 0.0)
    root_offset: tuple[float, float] = (0.0, 0.0)


#: The three species' mean crowns. Their proportions differ (broad and low,
#: long and narrow, short and tall), so that Procrustes distances between
#: species clearly exceed those within one. Cusp heights are all distinct,
#: the outlines carry odd lobes, the occlusal surfaces are tilted and the
#: root stubs lean, so none is symmetric.
SPECIES: dict[str, CrownShape] = {
    # broad, low, egg-shaped crown with four cusps, the mesio-lingual one tallest
    "alpha": CrownShape(
        half_length=5.7,
        half_width=5.2,
        squareness=3.4,
        lobes=((0.12, 1, 0.6), (0.04, 2, 0.9), (0.03, 3, 1.1)),
        cusps=(
            Cusp(-2.9, -2.2, 2.2, 1.4),
            Cusp(-2.3, 2.5, 3.0, 1.5),
            Cusp(2.4, -2.3, 1.6, 1.3),
            Cusp(3.1, 1.6, 1.0, 1.2),
        ),
        basin=Cusp(0.5, 0.3, 0.9, 1.7),
        crown_height=2.0,
        root_height=1.5,
        tilt=(0.03, 0.08),
        root_offset=(0.8, 0.3),
    ),
    # long, narrow crown with five cusps, the last a small distal hypoconulid
    "beta": CrownShape(
        half_length=7.0,
        half_width=3.4,
        squareness=3.8,
        lobes=((0.10, 1, 2.4), (0.04, 2, 0.3), (0.02, 3, 2.0)),
        cusps=(
            Cusp(-4.1, -1.5, 1.8, 1.2),
            Cusp(-3.5, 1.5, 3.0, 1.2),
            Cusp(0.4, -1.5, 1.3, 1.2),
            Cusp(1.2, 1.4, 1.9, 1.1),
            Cusp(5.0, 0.4, 0.8, 1.0),
        ),
        basin=Cusp(-0.8, 0.1, 0.7, 1.8),
        crown_height=2.6,
        root_height=3.4,
        tilt=(-0.04, 0.14),
        root_offset=(1.2, -0.8),
    ),
    # short, oval, tall crown with three cusps, one much taller
    "gamma": CrownShape(
        half_length=5.8,
        half_width=3.6,
        squareness=2.4,
        lobes=((0.10, 1, 4.0), (0.04, 3, 2.0), (0.03, 2, 1.0)),
        cusps=(
            Cusp(-1.9, -2.2, 4.0, 1.5),
            Cusp(-1.6, 2.1, 2.8, 1.5),
            Cusp(2.4, 0.6, 2.0, 1.6),
        ),
        basin=Cusp(0.6, -0.3, 1.2, 1.3),
        crown_height=3.4,
        root_height=3.4,
        tilt=(0.05, 0.09),
        root_offset=(-0.6, 0.5),
    ),
}


@dataclass(frozen=True)
class GridResolution:
    """Polar grid of a crown: ``n_theta`` angles and rings per part.

    ``n_theta * (n_occlusal + n_side + n_base - 1) + 2`` vertices and
    ``2 n_theta (n_occlusal + n_side + n_base - 1)`` triangles (the default:
    2,050 vertices, 4,096 triangles).
    """

    n_theta: int = 64
    n_occlusal: int = 16
    n_side: int = 12
    n_base: int = 5

    def __post_init__(self):
        for name, least in (("n_theta", 8), ("n_occlusal", 2), ("n_side", 2), ("n_base", 2)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
                raise MorphoalignError(f"grid resolution {name} must be an integer >= {least}, got {value!r}")

    @property
    def n_vertices(self) -> int:
        return self.n_theta * (self.n_occlusal + self.n_side + self.n_base - 1) + 2

    @property
    def n_faces(self) -> int:
        return 2 * self.n_theta * (self.n_occlusal + self.n_side + self.n_base - 1)


@dataclass(frozen=True)
class CrownMesh:
    """A closed triangle surface.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3), float64, millimetres
    faces : ndarray, shape (F, 3), int64, outward (counter-clockwise) orientation
    """

    vertices: np.ndarray
    faces: np.ndarray


#: Side-wall profile: knots of the radius factor f(t) (monotone cubic
#: interpolation). t runs from the occlusal rim (0) through the cervix
#: (CERVIX_T, z = 0) to the bottom of the root stub (1, z = -root_height); z
#: falls linearly in t on each of the two parts.
CERVIX_T = 0.5

#: Relative radius of the rings next to the two poles (occlusal and base).
FIRST_RING_RHO = 0.25
_PROFILE_T = np.array([0.0, 0.12, 0.3, 0.5, 0.75, 1.0])
_PROFILE_F = np.array([1.0, 1.035, 1.0, 0.84, 0.72, 0.64])


def outline_radius(shape: CrownShape, theta) -> np.ndarray:
    """Outline radius ``r(theta)`` in mm (superellipse times lobes), same shape as ``theta``."""
    theta = np.asarray(theta, dtype=np.float64)
    n = shape.squareness
    c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
    r = ((c / shape.half_length) ** n + (s / shape.half_width) ** n) ** (-1.0 / n)
    modulation = np.ones_like(theta)
    for amplitude, order, phase in shape.lobes:
        modulation += amplitude * np.cos(order * theta - phase)
    return r * modulation


def occlusal_height(shape: CrownShape, x, y, rho) -> np.ndarray:
    """Occlusal surface height ``h`` (mm above the cervix) at ``(x, y)`` of normalised radius ``rho``."""
    x, y, rho = (np.asarray(a, dtype=np.float64) for a in (x, y, rho))
    h = shape.crown_height - shape.rim_rounding * rho**6 + shape.tilt[0] * x + shape.tilt[1] * y
    for cusp in shape.cusps:
        h = h + cusp.height * np.exp(-((x - cusp.x) ** 2 + (y - cusp.y) ** 2) / (2 * cusp.width**2))
    b = shape.basin
    return h - b.height * np.exp(-((x - b.x) ** 2 + (y - b.y) ** 2) / (2 * b.width**2))


def _profile(t: np.ndarray) -> np.ndarray:
    from scipy.interpolate import PchipInterpolator

    return PchipInterpolator(_PROFILE_T, _PROFILE_F)(t)


def crown_mesh(shape: CrownShape, resolution: GridResolution = GridResolution()) -> CrownMesh:
    """Triangulate a crown on the polar grid described in the module docstring.

    Vertex order: occlusal pole, then rings from the occlusal centre outwards,
    down the side wall and in across the base (``n_theta`` vertices each,
    angle increasing counter-clockwise seen from ``+z``), then the base pole.

    Parameters
    ----------
    shape : CrownShape
    resolution : GridResolution

    Returns
    -------
    CrownMesh
        ``resolution.n_vertices`` vertices and ``resolution.n_faces`` triangles.

    Notes
    -----
    ``O(V)`` time. The surface is embedded (no self-intersection) when, at
    every angle ``theta``, the occlusal surface stays above ``0.4`` of the rim
    height ``h(r(theta))``: the side wall comes inside the outline (``f < 1``)
    only below that height, at the same angle, and the root stub and base
    lie below the cervix ``z = 0``. This holds for all :data:`SPECIES` and
    their variation (tested).
    """
    nt = resolution.n_theta
    theta = 2.0 * np.pi * np.arange(nt) / nt
    r = outline_radius(shape, theta)
    cos_t, sin_t = np.cos(theta), np.sin(theta)

    rings = []
    # occlusal surface: rings at normalised radius rho evenly from
    # FIRST_RING_RHO to 1; starting away from the pole keeps the fan
    # triangles there wider than the vertex noise
    for i in range(resolution.n_occlusal):
        rho = FIRST_RING_RHO + (1.0 - FIRST_RING_RHO) * i / (resolution.n_occlusal - 1)
        x, y = rho * r * cos_t, rho * r * sin_t
        rings.append(np.column_stack([x, y, occlusal_height(shape, x, y, rho)]))
    rim_height = rings[-1][:, 2]
    # side wall and root stub: t = j / n_side, j = 1..n_side (t = 0 is the rim)
    for j in range(1, resolution.n_side + 1):
        t = j / resolution.n_side
        f = float(_profile(np.array([t]))[0])
        lean = max(0.0, (t - CERVIX_T) / (1.0 - CERVIX_T))
        if t <= CERVIX_T:
            z = rim_height * (1.0 - t / CERVIX_T)
        else:
            z = np.full(nt, -shape.root_height * lean)
        x = f * r * cos_t + lean * shape.root_offset[0]
        y = f * r * sin_t + lean * shape.root_offset[1]
        rings.append(np.column_stack([x, y, z]))
    # base: rings shrinking towards the base pole, gently domed downwards
    f_end = float(_PROFILE_F[-1])
    dome = 0.3
    for j in range(1, resolution.n_base):
        q = 1.0 - (1.0 - FIRST_RING_RHO) * j / (resolution.n_base - 1)
        z = np.full(nt, -shape.root_height - dome * (1.0 - q**2))
        x = q * f_end * r * cos_t + shape.root_offset[0]
        y = q * f_end * r * sin_t + shape.root_offset[1]
        rings.append(np.column_stack([x, y, z]))

    top_pole = np.array([[0.0, 0.0, float(occlusal_height(shape, 0.0, 0.0, 0.0))]])
    base_pole = np.array([[shape.root_offset[0], shape.root_offset[1], -shape.root_height - dome]])
    vertices = np.vstack([top_pole, *rings, base_pole])

    n_rings = len(rings)
    k = np.arange(nt)
    k1 = (k + 1) % nt
    faces = [np.column_stack([np.zeros(nt, dtype=np.int64), 1 + k, 1 + k1])]
    for ring in range(n_rings - 1):
        upper, lower = 1 + ring * nt, 1 + (ring + 1) * nt
        faces.append(np.column_stack([upper + k, lower + k, lower + k1]))
        faces.append(np.column_stack([upper + k, lower + k1, upper + k1]))
    last, pole = 1 + (n_rings - 1) * nt, len(vertices) - 1
    faces.append(np.column_stack([np.full(nt, pole), last + k1, last + k]))
    return CrownMesh(vertices=vertices, faces=np.vstack(faces).astype(np.int64))


def species_template(species: str, resolution: GridResolution = GridResolution()) -> CrownMesh:
    """The mean crown of ``species`` (a key of :data:`SPECIES`) in the template frame."""
    if species not in SPECIES:
        raise MorphoalignError(f"unknown species {species!r} (expected one of {', '.join(SPECIES)})")
    return crown_mesh(SPECIES[species], resolution)


@dataclass(frozen=True)
class Variation:
    """Standard deviations of the individual variation of a crown's parameters.

    Each parameter gets an independent Gaussian perturbation, truncated at
    2.5 standard deviations so that a specimen never drifts far from its
    species. Relative ones multiply the parameter by ``1 + sd * z``.

    Attributes
    ----------
    outline : float
        Relative sd of the half-length and half-width.
    cusp_position : float
        Sd of each cusp's and the basin's ``x`` and ``y`` (mm).
    cusp_height : float
        Relative sd of cusp heights and basin depth.
    cusp_width : float
        Relative sd of cusp and basin widths.
    crown_height : float
        Relative sd of the crown height.
    """

    outline: float = 0.02
    cusp_position: float = 0.12
    cusp_height: float = 0.06
    cusp_width: float = 0.04
    crown_height: float = 0.03


def vary_shape(shape: CrownShape, rng: np.random.Generator, variation: Variation = Variation()) -> CrownShape:
    """A random individual of a species: ``shape`` with the parameters of :class:`Variation` perturbed.

    Outline lobes, tilt, rim rounding and the root stay the species'. The
    draws are made in a fixed order (half-length, half-width, crown height,
    then per cusp and finally the basin: x, y, height, width), so the same
    generator state gives the same individual.
    """

    def z() -> float:
        return float(np.clip(rng.standard_normal(), -2.5, 2.5))

    def vary_cusp(c: Cusp) -> Cusp:
        return Cusp(
            x=c.x + variation.cusp_position * z(),
            y=c.y + variation.cusp_position * z(),
            height=c.height * (1.0 + variation.cusp_height * z()),
            width=c.width * (1.0 + variation.cusp_width * z()),
        )

    half_length = shape.half_length * (1.0 + variation.outline * z())
    half_width = shape.half_width * (1.0 + variation.outline * z())
    crown_height = shape.crown_height * (1.0 + variation.crown_height * z())
    cusps = tuple(vary_cusp(c) for c in shape.cusps)
    basin = vary_cusp(shape.basin)
    return replace(
        shape,
        half_length=half_length,
        half_width=half_width,
        crown_height=crown_height,
        cusps=cusps,
        basin=basin,
    )


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix (3, 3), ``det = +1``, uniformly distributed on SO(3).

    A standard normal 4-vector, normalised, is a uniform unit quaternion;
    ``q`` and ``-q`` give the same rotation.
    """
    w, x, y, z = rng.standard_normal(4)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class SpecimenTruth:
    """The known placement of one synthetic specimen.

    ``vertex_on_disk = scale * (orthogonal @ vertex_template) + translation``.

    Attributes
    ----------
    id : str
        Specimen ID (the file stem).
    species : str
    file : str
        File name relative to the collection folder.
    orthogonal : ndarray, shape (3, 3)
        ``M``: the rotation, times :data:`MIRROR` on the right when reflected.
    translation : ndarray, shape (3,), mm
    scale : float
    reflected : bool
        ``det(orthogonal) < 0``.
    """

    id: str
    species: str
    file: str
    orthogonal: np.ndarray
    translation: np.ndarray
    scale: float
    reflected: bool

    def to_disk(self, template_points) -> np.ndarray:
        """Template-frame points (n, 3) to file coordinates: ``s M v + t``."""
        return self.scale * (np.asarray(template_points, dtype=np.float64) @ self.orthogonal.T) + self.translation

    def to_template(self, disk_points) -> np.ndarray:
        """File coordinates (n, 3) back to the template frame: ``M^T (x - t) / s``."""
        return ((np.asarray(disk_points, dtype=np.float64) - self.translation) @ self.orthogonal) / self.scale


def expected_alignment(p: SpecimenTruth, q: SpecimenTruth) -> np.ndarray:
    """The true orthogonal map (3, 3) taking specimen ``p``'s normalised cloud onto ``q``'s.

    ``M_q M_p^T``, in the convention of ``PairAlignment.rotation``. Exact (up
    to individual variation, noise and sampling) for two specimens of one
    species; for two species it is the alignment of their template frames.
    """
    return q.orthogonal @ p.orthogonal.T


@dataclass(frozen=True)
class SyntheticSpecimen:
    """One synthetic specimen: its truth and its geometry.

    Attributes
    ----------
    truth : SpecimenTruth
    path : Path
        The PLY file written.
    vertices : ndarray, shape (V, 3)
        Vertices exactly as written to the file (mm).
    faces : ndarray, shape (F, 3), int64
        Triangles as written (indices into ``vertices``).
    template_vertices : ndarray, shape (V, 3)
        The same vertices in the template frame, noise included.
    shape_vertices : ndarray, shape (V, 3)
        The noise-free individual crown in the template frame.
    grid_index : ndarray of int64, shape (V,)
        Grid index of each file vertex (see :func:`crown_mesh`): file vertex
        ``i`` of any two specimens with equal ``grid_index[i]`` is the same
        parametric point of their crowns.
    """

    truth: SpecimenTruth
    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    template_vertices: np.ndarray
    shape_vertices: np.ndarray
    grid_index: np.ndarray

    @property
    def id(self) -> str:
        return self.truth.id

    @property
    def species(self) -> str:
        return self.truth.species


def _check_counts(n_per_species) -> tuple[int, ...]:
    try:
        counts = tuple(int(n) for n in n_per_species)
    except (TypeError, ValueError):
        raise MorphoalignError(f"specimens per species must be integers, got {n_per_species!r}") from None
    if not 1 <= len(counts) <= len(SPECIES):
        raise MorphoalignError(
            f"specimens per species: give 1 to {len(SPECIES)} counts (one per species), got {len(counts)}"
        )
    if any(n < 0 for n in counts) or sum(counts) < 1:
        raise MorphoalignError(f"specimens per species must be non-negative with a positive total, got {counts}")
    return counts


def _is_reflected(seed: int, species_index: int, member: int) -> bool:
    # Members are taken in blocks of three, one of each block (chosen at
    # random) reflected: about a third of each species, both handednesses in
    # every species of three or more, and independent of how many members
    # follow, so adding specimens leaves the earlier ones unchanged.
    block, slot = divmod(member, 3)
    rng = np.random.default_rng(np.random.SeedSequence([seed, species_index, block, 1]))
    return slot == int(rng.integers(3))


def make_collection(
    out_dir,
    *,
    n_per_species=(4, 3, 3),
    seed: int = 0,
    noise: float = 0.01,
    variation: Variation = Variation(),
    resolution: GridResolution = GridResolution(),
    scale_range: tuple[float, float] = (0.8, 1.25),
    translation_range: float = 30.0,
) -> list[SyntheticSpecimen]:
    """Write a synthetic collection of crowns and its ground truth to ``out_dir``.

    For species ``s`` (in :data:`SPECIES` order) and member ``j`` the specimen
    ``{s}_{j+1:02d}.ply`` (binary PLY) is its species crown varied by
    ``variation`` (:func:`vary_shape`), plus independent Gaussian noise of sd
    ``noise`` mm on each template-frame coordinate, placed by
    ``x = scale * (M @ v) + t`` with ``M`` a uniform random rotation (times
    :data:`MIRROR` for one member of each block of three of a species), ``scale`` log-uniform
    in ``scale_range`` and ``t`` uniform in ``[-translation_range,
    translation_range]^3`` mm. Vertex and face order are shuffled. The truth
    goes to ``out_dir/truth.json``.

    Parameters
    ----------
    out_dir : str or Path
        Created if missing. Existing files of the same names are replaced; a
        folder already holding other meshes is refused.
    n_per_species : sequence of int
        Specimens of each species, in :data:`SPECIES` order (shorter
        sequences use the first species only).
    seed : int
        Non-negative; the same seed and options give byte-identical files.
        Each specimen draws from its own stream ``SeedSequence([seed, species,
        member])``, so adding specimens does not change the others.
    noise : float
        Vertex noise sd in template millimetres (before scaling).
    variation : Variation
    resolution : GridResolution
    scale_range : (float, float)
    translation_range : float

    Returns
    -------
    list of SyntheticSpecimen
        In file-name order.

    Raises
    ------
    MorphoalignError
        Bad options, ``out_dir`` is a file, or it holds other meshes.

    Notes
    -----
    ``O(N V)`` time for ``N`` specimens of ``V`` vertices; a fraction of a
    second for the default ten.
    """
    from morphoalign.io.meshes import MESH_EXTENSIONS, atomic_write_text, write_ply

    counts = _check_counts(n_per_species)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise MorphoalignError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    if not (np.isfinite(noise) and noise >= 0):
        raise MorphoalignError(f"noise must be a non-negative number of mm, got {noise!r}")
    lo, hi = scale_range
    if not 0 < lo <= hi:
        raise MorphoalignError(f"scale range must satisfy 0 < low <= high, got {scale_range!r}")
    if not (np.isfinite(translation_range) and translation_range >= 0):
        raise MorphoalignError(f"translation range must be a non-negative number of mm, got {translation_range!r}")

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise MorphoalignError(f"{out_dir}: exists and is not a folder")
    names = list(SPECIES)
    ids = [f"{names[s]}_{j + 1:02d}" for s, n in enumerate(counts) for j in range(n)]
    if out_dir.is_dir():
        others = sorted(
            p.name
            for p in out_dir.iterdir()
            if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS and p.stem not in ids
        )
        if others:
            shown = ", ".join(others[:3]) + (" ..." if len(others) > 3 else "")
            raise MorphoalignError(f"{out_dir}: already holds other meshes ({shown}); choose an empty folder")
    out_dir.mkdir(parents=True, exist_ok=True)

    specimens: list[SyntheticSpecimen] = []
    for s, n in enumerate(counts):
        species = names[s]
        for j in range(n):
            rng = np.random.default_rng(np.random.SeedSequence([seed, s, j]))
            shape = vary_shape(SPECIES[species], rng, variation)
            mesh = crown_mesh(shape, resolution)
            noisy = mesh.vertices + noise * rng.standard_normal(mesh.vertices.shape)
            reflected = _is_reflected(seed, s, j)
            orthogonal = random_rotation(rng)
            if reflected:
                orthogonal = orthogonal @ MIRROR
            scale = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            translation = rng.uniform(-translation_range, translation_range, size=3)
            # shuffle vertex and face order: file vertex i is grid vertex order[i]
            order = rng.permutation(len(noisy))
            position = np.empty_like(order)
            position[order] = np.arange(len(order))
            faces = position[mesh.faces[rng.permutation(len(mesh.faces))]]
            if reflected:
                # a reflection reverses the winding; restore outward faces, as
                # a scan of the antimere would have
                faces = faces[:, [0, 2, 1]]
            sid = ids[len(specimens)]
            truth = SpecimenTruth(
                id=sid,
                species=species,
                file=f"{sid}.ply",
                orthogonal=orthogonal,
                translation=translation,
                scale=scale,
                reflected=reflected,
            )
            vertices = truth.to_disk(noisy[order])
            path = out_dir / truth.file
            write_ply(path, vertices, faces)
            specimens.append(
                SyntheticSpecimen(
                    truth=truth,
                    path=path,
                    vertices=vertices,
                    faces=faces.astype(np.int64),
                    template_vertices=noisy[order],
                    shape_vertices=mesh.vertices[order],
                    grid_index=order.astype(np.int64),
                )
            )

    document = {
        "format": "morphoalign synthetic truth",
        "version": 1,
        "convention": CONVENTION,
        "units": "mm",
        "seed": seed,
        "n_per_species": list(counts),
        "noise_sd_mm": float(noise),
        "variation": {k: float(v) for k, v in asdict(variation).items()},
        "species": {
            name: {"cusps": len(SPECIES[name].cusps), "members": counts[s] if s < len(counts) else 0}
            for s, name in enumerate(names)
        },
        "specimens": [
            {
                "id": sp.truth.id,
                "file": sp.truth.file,
                "species": sp.truth.species,
                "orthogonal": [[float(v) for v in row] for row in sp.truth.orthogonal],
                "det": float(np.linalg.det(sp.truth.orthogonal)),
                "reflected": sp.truth.reflected,
                "translation": [float(v) for v in sp.truth.translation],
                "scale": sp.truth.scale,
            }
            for sp in specimens
        ],
    }
    atomic_write_text(out_dir / TRUTH_FILE, json.dumps(document, indent=2) + "\n")
    return specimens


def load_truth(folder) -> list[SpecimenTruth]:
    """Read ``folder/truth.json`` written by :func:`make_collection`.

    Returns
    -------
    list of SpecimenTruth
        In the file's order (file-name order).

    Raises
    ------
    MorphoalignError
        Missing or malformed file.
    """
    path = Path(folder) / TRUTH_FILE
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        return [
            SpecimenTruth(
                id=str(rec["id"]),
                species=str(rec["species"]),
                file=str(rec["file"]),
                orthogonal=np.array(rec["orthogonal"], dtype=np.float64).reshape(3, 3),
                translation=np.array(rec["translation"], dtype=np.float64).reshape(3),
                scale=float(rec["scale"]),
                reflected=bool(rec["reflected"]),
            )
            for rec in document["specimens"]
        ]
    except FileNotFoundError:
        raise MorphoalignError(f"{path}: no such file (not a synthetic collection?)") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise MorphoalignError(f"{path}: malformed truth file ({type(exc).__name__}: {exc})") from None
