"""The paper's controllers as pure step objects."""

from piezoctl.controllers.composite import CompositeController, make_controller
from piezoctl.controllers.law import PARTS

__all__ = ["CompositeController", "make_controller", "PARTS"]
