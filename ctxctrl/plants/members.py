"""Members of a plant class for a class given by object, name or file (the public API, a user's edge): its
nominal plant (:func:`nominal_plant`), random members (:func:`sample_plants`), its default start
(:func:`initial_conditions`) and random rest points (:func:`sample_initial_conditions`), each the class's method
of that name after :func:`ctxctrl.plants.get`.
"""

from __future__ import annotations

from .loading import get
from .plant_class import InitialConditions, PlantBatch, PlantClass

__all__ = ["nominal_plant", "sample_plants", "initial_conditions", "sample_initial_conditions"]


def nominal_plant(n: int = 1, *, plant: str | PlantClass) -> PlantBatch:
    """Make ``n`` copies of the nominal plant of a class.

    Parameters
    ----------
    n : int
        Number of plants, >= 1.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).

    Returns
    -------
    PlantBatch
        ``n`` rows of :attr:`PlantClass.nominal`.

    Raises
    ------
    ValueError
        If ``n`` is not an integer >= 1 or ``plant`` is unknown.

    Examples
    --------
    >>> nominal_plant(3, plant="cstr").theta.shape == (3, get("cstr").n_constants)
    True
    """
    return get(plant).nominal_plant(n)  # the public API: a user's name or file resolved here


def sample_plants(
    n: int,
    perturbation: float | None = None,
    seed: int | None = None,
    *,
    only=None,
    levels=None,
    plant: str | PlantClass,
) -> PlantBatch:
    """Draw ``n`` random members of a class: each constant ``nominal * (1 + U[-p, p])``, independently.

    Parameters
    ----------
    n : int
        Number of plants, >= 1.
    perturbation : float, optional
        One half-width ``p`` for every constant, a fraction in ``[0, MAX_PERTURBATION]`` (0.05 = ±5 %); ``0``
        gives the nominal plant. Default: the class's own levels (:attr:`PlantClass.perturbation_levels`).
    seed : int, optional
        Seed of a private generator: the same seed gives the same plants.
    only : sequence of str, optional
        Perturb only these constants (names of :attr:`PlantClass.constant_names`); the others stay nominal.
    levels : mapping of str to float, optional
        Per-constant half-widths (fractions) replacing the others for those constants.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).

    Returns
    -------
    PlantBatch
        ``n`` plants; members the class does not admit (:attr:`PlantClass.admissible`) are redrawn.

    Raises
    ------
    ValueError
        For a level outside ``[0, MAX_PERTURBATION]``, an unknown constant name, ``only`` given as one string,
        or an unknown class.

    See Also
    --------
    PlantClass.sample_plants : The same draw as a method of the class.

    Examples
    --------
    >>> deviation = sample_plants(4, 0.0, seed=1, levels={"UA2": 0.2}, plant="evaporator").relative_deviation()
    >>> int(deviation.std(0).argmax()) == get("evaporator").constant_names.index("UA2")
    True
    """
    return get(plant).sample_plants(
        n, perturbation, seed, only=only, levels=levels
    )  # the public API: a user's name or file resolved here


def initial_conditions(n: int = 1, *, plant: str | PlantClass) -> InitialConditions:
    """Make the class's default start for ``n`` episodes: :attr:`PlantClass.x0` with the nominal input holding it.

    Parameters
    ----------
    n : int
        Number of episodes, >= 1.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).

    Returns
    -------
    InitialConditions
        ``n`` copies of the class's initial state and of its holding input :attr:`PlantClass.u0`.

    Raises
    ------
    ValueError
        If ``n`` is not an integer >= 1 or ``plant`` is unknown.
    """
    return get(plant).initial_conditions(n)  # the public API: a user's name or file resolved here


def sample_initial_conditions(
    n: int, seed: int | None = None, *, plant: str | PlantClass, **ranges
) -> InitialConditions:
    """Draw random *consistent* initial conditions of a class: rest points of its nominal plant.

    Parameters
    ----------
    n : int
        Number of episodes, >= 1.
    seed : int, optional
        Seed of a private generator.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).
    **ranges
        ``output_range=(low, high)`` (output unit; default :attr:`PlantClass.setpoint_range`) and, per free
        state of :attr:`PlantClass.free_states`, its ``(low, high)`` range (that state's unit).

    Returns
    -------
    InitialConditions
        States at rest with ``u_{-1}`` the nominal input that holds them, inside the inputs' range.

    Raises
    ------
    ValueError
        For a range that is not ``(low, high)`` with ``low <= high``, a name that is not a free state, or no
        rest point with its holding input inside the inputs' range in 100 draws.

    See Also
    --------
    PlantClass.sample_initial_conditions : The same draw as a method of the class.
    """
    return get(plant).sample_initial_conditions(
        n, seed, **ranges
    )  # the public API: a user's name or file resolved here
