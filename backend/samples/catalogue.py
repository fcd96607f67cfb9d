"""Object styles of the simulated houses: caption, colour and surface pattern per mpcat40 category.

Every placed object draws one :class:`Style` of its category. The caption is what the simulated
mapping methods embed with the text encoder, so the captions are written the way a person would
describe the object ("a white fabric sofa", "a striped cushion"), not tuned to the label names:
some are easy for a 40-label argmax ("a wooden chest of drawers"), some are confusable on purpose,
as real visual-language features are ("a wooden desk" sits closer to "furniture" than to "table",
"a leather ottoman" closer to "sofa" than to "seating").

The whole caption vocabulary is embedded in one fixed batch (:func:`all_captions`), so an
embedding never depends on which houses are generated (byte-identical maps).
"""

from __future__ import annotations

from dataclasses import dataclass

RGB = tuple[int, int, int]

# Surface patterns and what they do to the per-voxel colour (see voxelise.texture).
PATTERNS = ("plain", "fabric", "wood", "tiles", "checkered", "striped", "leather", "metal", "glass",
            "marble", "brick", "floral", "books")


@dataclass(frozen=True)
class Style:
    """One look of an object: its caption, main colour, surface pattern and secondary colour."""

    caption: str
    rgb: RGB
    pattern: str = "plain"
    rgb2: RGB = (40, 40, 40)
    material: str = ""  # the material or pattern attribute named in the caption

    def __post_init__(self) -> None:
        assert self.pattern in PATTERNS, self.pattern


S = Style

STYLES: dict[str, tuple[Style, ...]] = {
    "wall": (
        S("a white painted wall", (238, 238, 232), "plain", material="paint"),
        S("a light grey painted wall", (200, 203, 206), "plain", material="paint"),
        S("a pale blue painted wall", (196, 212, 228), "plain", material="paint"),
        S("a beige painted wall", (222, 208, 186), "plain", material="paint"),
    ),
    "tiled_wall": (  # bathroom walls: label wall
        S("a white tiled wall", (232, 236, 238), "tiles", (170, 175, 178), "tiles"),
        S("a wall with small blue tiles", (120, 160, 200), "tiles", (220, 225, 230), "tiles"),
    ),
    "floor": (
        S("a light oak wooden floor", (196, 160, 115), "wood", (170, 130, 90), "wood"),
        S("a dark wooden parquet floor", (118, 80, 52), "wood", (90, 60, 38), "wood"),
        S("a beige carpet floor", (200, 186, 160), "fabric", material="carpet"),
    ),
    "tiled_floor": (  # kitchen and bathroom floors: label floor
        S("a grey tiled floor", (150, 152, 156), "tiles", (110, 110, 112), "tiles"),
        S("a black and white checkered tile floor", (235, 235, 235), "checkered", (30, 30, 30), "tiles"),
        S("a terracotta tiled floor", (176, 98, 62), "tiles", (140, 120, 100), "tiles"),
    ),
    "ceiling": (
        S("a white ceiling", (246, 246, 244), "plain", material="paint"),
        S("a white plaster ceiling", (240, 238, 232), "plain", material="plaster"),
    ),
    "door": (
        S("a white wooden door", (236, 236, 230), "wood", (215, 215, 210), "wood"),
        S("a dark brown wooden door", (92, 62, 40), "wood", (70, 45, 30), "wood"),
        S("a grey painted door", (150, 154, 158), "plain", material="paint"),
    ),
    "window": (
        S("a window with a white frame", (228, 236, 242), "glass", (250, 250, 250), "glass"),
        S("a glass window with a black frame", (150, 180, 200), "glass", (40, 40, 42), "glass"),
    ),
    "sofa": (
        S("a white fabric sofa", (236, 232, 224), "fabric", material="fabric"),
        S("a grey fabric sofa", (140, 140, 146), "fabric", material="fabric"),
        S("a brown leather sofa", (110, 70, 45), "leather", material="leather"),
        S("a dark blue velvet sofa", (42, 56, 102), "fabric", material="velvet"),
    ),
    "cushion": (
        S("a striped cushion", (200, 60, 60), "striped", (240, 240, 236), "striped"),
        S("a yellow cushion", (232, 190, 60), "fabric", material="fabric"),
        S("a blue patterned cushion", (60, 90, 160), "floral", (230, 230, 240), "patterned"),
        S("a green velvet cushion", (60, 120, 80), "fabric", material="velvet"),
    ),
    "pillow": (  # pillows on beds: label cushion
        S("a white pillow", (244, 244, 242), "fabric", material="cotton"),
        S("a grey striped pillow", (160, 160, 165), "striped", (230, 230, 230), "striped"),
    ),
    "chair": (
        S("a wooden dining chair", (150, 105, 65), "wood", (120, 80, 50), "wood"),
        S("a white plastic chair", (236, 236, 236), "plain", material="plastic"),
        S("a black metal chair", (35, 35, 38), "metal", material="metal"),
    ),
    "office_chair": (  # label chair
        S("a black office chair", (30, 30, 32), "leather", material="leather"),
        S("a grey mesh office chair", (110, 112, 116), "fabric", material="mesh"),
    ),
    "armchair": (  # label chair
        S("a grey armchair", (130, 130, 136), "fabric", material="fabric"),
        S("a green velvet armchair", (50, 110, 80), "fabric", material="velvet"),
        S("a brown leather armchair", (120, 75, 45), "leather", material="leather"),
    ),
    "table": (
        S("a wooden dining table", (160, 115, 70), "wood", (130, 90, 55), "wood"),
        S("a white round table", (236, 236, 232), "plain", material="paint"),
        S("a black metal table", (40, 40, 44), "metal", material="metal"),
    ),
    "coffee_table": (  # label table
        S("a glass coffee table", (196, 218, 224), "glass", (60, 60, 60), "glass"),
        S("a low wooden coffee table", (140, 98, 60), "wood", (110, 75, 45), "wood"),
    ),
    "desk": (  # label table
        S("a wooden desk", (150, 110, 70), "wood", (125, 88, 55), "wood"),
        S("a white office desk", (236, 236, 234), "plain", material="laminate"),
    ),
    "picture": (
        S("a framed landscape painting", (80, 120, 160), "floral", (90, 150, 80), "oil paint"),
        S("a colourful abstract painting", (200, 80, 40), "floral", (40, 90, 200), "acrylic"),
        S("a black and white photograph in a frame", (128, 128, 128), "striped", (30, 30, 30), "photo"),
        S("a framed poster", (220, 180, 60), "floral", (200, 40, 60), "paper"),
    ),
    "cabinet": (
        S("a wooden cabinet", (150, 100, 60), "wood", (120, 80, 48), "wood"),
        S("a grey cabinet", (150, 152, 156), "plain", material="laminate"),
    ),
    "kitchen_cabinet": (  # label cabinet
        S("a white kitchen cabinet", (240, 240, 238), "plain", material="laminate"),
        S("a dark green kitchen cabinet", (50, 80, 64), "plain", material="paint"),
        S("a wooden kitchen cabinet", (170, 125, 80), "wood", (140, 100, 62), "wood"),
    ),
    "wall_cabinet": (  # label cabinet
        S("a white wall cabinet", (240, 240, 238), "plain", material="laminate"),
        S("a grey wall cabinet", (160, 162, 166), "plain", material="laminate"),
    ),
    "wardrobe": (  # label cabinet
        S("a tall white wardrobe", (238, 238, 234), "plain", material="laminate"),
        S("a tall wooden wardrobe", (140, 96, 58), "wood", (115, 78, 46), "wood"),
    ),
    "nightstand": (  # label cabinet
        S("a white bedside cabinet", (238, 238, 234), "plain", material="laminate"),
        S("a small wooden bedside cabinet", (150, 104, 64), "wood", (122, 84, 50), "wood"),
    ),
    "vanity": (  # label cabinet
        S("a white bathroom vanity cabinet", (240, 240, 240), "plain", material="laminate"),
        S("a wooden bathroom cabinet", (160, 118, 76), "wood", (130, 95, 60), "wood"),
    ),
    "filing_cabinet": (  # label cabinet
        S("a grey metal filing cabinet", (140, 142, 146), "metal", material="metal"),
    ),
    "chest_of_drawers": (
        S("a wooden chest of drawers", (140, 95, 60), "wood", (112, 75, 46), "wood"),
        S("a white chest of drawers", (238, 238, 234), "plain", material="paint"),
        S("a small dresser with drawers", (180, 150, 110), "wood", (150, 120, 85), "wood"),
    ),
    "plant": (
        S("a green potted plant", (60, 130, 60), "floral", (40, 100, 40), "leaves"),
        S("a tall leafy plant in a pot", (70, 140, 70), "floral", (50, 110, 45), "leaves"),
        S("a potted fern", (90, 150, 70), "floral", (60, 120, 50), "leaves"),
    ),
    "sink": (
        S("a white ceramic sink", (245, 245, 245), "plain", material="ceramic"),
        S("a white washbasin", (242, 244, 244), "plain", material="ceramic"),
    ),
    "kitchen_sink": (  # label sink
        S("a stainless steel kitchen sink", (182, 184, 188), "metal", material="steel"),
        S("a white ceramic kitchen sink", (244, 244, 242), "plain", material="ceramic"),
    ),
    "toilet": (
        S("a white toilet", (246, 246, 246), "plain", material="ceramic"),
        S("a white ceramic toilet", (240, 242, 242), "plain", material="ceramic"),
    ),
    "stool": (
        S("a wooden bar stool", (150, 100, 60), "wood", (120, 80, 48), "wood"),
        S("a black metal stool", (36, 36, 40), "metal", material="metal"),
        S("a round white stool", (240, 240, 238), "plain", material="plastic"),
    ),
    "towel": (
        S("a white towel", (246, 246, 242), "fabric", material="cotton"),
        S("a blue bath towel", (70, 110, 170), "fabric", material="cotton"),
        S("a striped towel", (220, 120, 60), "striped", (245, 240, 230), "striped"),
    ),
    "mirror": (
        S("a round mirror", (205, 214, 220), "glass", (180, 180, 180), "glass"),
        S("a rectangular bathroom mirror", (200, 210, 218), "glass", (220, 220, 220), "glass"),
        S("a tall standing mirror", (198, 208, 214), "glass", (60, 50, 40), "glass"),
    ),
    "tv": (  # label tv_monitor
        S("a black flat screen tv", (22, 22, 24), "glass", (10, 10, 12), "glass"),
        S("a large black television", (28, 28, 30), "glass", (12, 12, 14), "glass"),
    ),
    "monitor": (  # label tv_monitor
        S("a computer monitor", (30, 30, 36), "glass", (12, 12, 16), "glass"),
        S("a white computer screen", (230, 230, 232), "glass", (30, 30, 34), "glass"),
    ),
    "shower": (
        S("a glass shower cubicle", (210, 226, 232), "glass", (200, 200, 204), "glass"),
        S("a walk-in shower with glass panels", (206, 222, 228), "glass", (180, 182, 186), "glass"),
    ),
    "bathtub": (
        S("a white bathtub", (246, 246, 246), "plain", material="enamel"),
        S("a white ceramic bathtub", (242, 242, 240), "plain", material="ceramic"),
    ),
    "counter": (
        S("a white marble kitchen counter", (230, 230, 228), "marble", (170, 170, 176), "marble"),
        S("a black granite countertop", (42, 42, 44), "marble", (90, 90, 92), "granite"),
        S("a wooden kitchen worktop", (172, 126, 80), "wood", (142, 100, 62), "wood"),
    ),
    "fireplace": (
        S("a brick fireplace", (150, 72, 52), "brick", (190, 180, 170), "brick"),
        S("a white stone fireplace", (226, 222, 214), "marble", (190, 186, 180), "stone"),
    ),
    "ceiling_lamp": (  # label lighting
        S("a white ceiling lamp", (242, 242, 232), "plain", material="glass"),
        S("a brass pendant light", (182, 150, 80), "metal", material="brass"),
        S("a round paper lamp shade", (240, 232, 210), "fabric", material="paper"),
    ),
    "floor_lamp": (  # label lighting
        S("a black floor lamp", (30, 30, 30), "metal", (230, 220, 200), "metal"),
        S("a tall brass floor lamp", (180, 150, 84), "metal", (240, 230, 210), "brass"),
    ),
    "desk_lamp": (  # label lighting
        S("a small desk lamp", (40, 40, 44), "metal", material="metal"),
        S("a white bedside lamp", (240, 236, 226), "fabric", material="fabric"),
    ),
    "shelving": (
        S("a wooden bookshelf", (140, 100, 60), "wood", (115, 80, 48), "wood"),
        S("a white shelving unit", (238, 238, 234), "plain", material="laminate"),
        S("a black metal shelf", (40, 40, 44), "metal", material="metal"),
    ),
    "blinds": (
        S("white venetian blinds", (242, 242, 240), "striped", (210, 210, 208), "slats"),
        S("a grey roller blind", (150, 152, 156), "fabric", material="fabric"),
    ),
    "curtain": (
        S("long beige curtains", (216, 200, 170), "fabric", material="linen"),
        S("dark blue curtains", (40, 52, 96), "fabric", material="velvet"),
        S("white sheer curtains", (244, 244, 240), "fabric", material="sheer"),
        S("red striped curtains", (180, 40, 40), "striped", (236, 220, 200), "striped"),
    ),
    "seating": (
        S("a leather ottoman", (100, 60, 40), "leather", material="leather"),
        S("a wooden bench", (150, 110, 70), "wood", (120, 86, 52), "wood"),
        S("a round fabric pouf", (200, 170, 120), "fabric", material="fabric"),
    ),
    "board_panel": (
        S("a white whiteboard", (250, 250, 250), "plain", (60, 60, 200), "enamel"),
        S("a cork notice board", (180, 140, 90), "fabric", (150, 110, 70), "cork"),
    ),
    "furniture": (
        S("a wooden tv stand", (130, 92, 58), "wood", (105, 72, 44), "wood"),
        S("a low white sideboard", (236, 236, 232), "plain", material="laminate"),
    ),
    "coat_rack": (  # label furniture
        S("a wooden coat rack", (140, 100, 62), "wood", (110, 78, 48), "wood"),
        S("a metal clothes rack", (60, 60, 64), "metal", material="metal"),
    ),
    "appliances": (
        S("a stainless steel refrigerator", (190, 192, 196), "metal", material="steel"),
        S("a white fridge", (240, 240, 240), "plain", material="enamel"),
    ),
    "oven": (  # label appliances
        S("a black oven", (36, 36, 38), "glass", (20, 20, 20), "glass"),
        S("a stainless steel cooker", (180, 182, 186), "metal", (30, 30, 30), "steel"),
    ),
    "microwave": (  # label appliances
        S("a microwave oven", (220, 220, 222), "metal", (30, 30, 34), "metal"),
        S("a black microwave", (34, 34, 36), "glass", (60, 60, 60), "glass"),
    ),
    "washing_machine": (  # label appliances
        S("a white washing machine", (242, 242, 242), "plain", (60, 60, 64), "enamel"),
    ),
    "clothes": (
        S("a pile of folded clothes", (90, 110, 160), "fabric", (200, 60, 60), "cotton"),
        S("a stack of folded t-shirts", (220, 200, 60), "fabric", (60, 60, 60), "cotton"),
        S("a blue shirt", (60, 90, 170), "fabric", material="cotton"),
    ),
    "hanging_clothes": (  # label clothes
        S("shirts hanging on hangers", (170, 60, 60), "fabric", (60, 60, 160), "cotton"),
        S("a grey coat", (110, 110, 114), "fabric", material="wool"),
    ),
    "books": (  # label objects
        S("a row of colourful books", (170, 50, 50), "books", (40, 80, 160), "paper"),
        S("a stack of books", (60, 100, 60), "books", (200, 170, 60), "paper"),
    ),
    "objects": (
        S("a ceramic vase", (60, 110, 150), "plain", material="ceramic"),
        S("a fruit bowl", (200, 160, 60), "floral", (200, 50, 40), "ceramic"),
        S("a cardboard box", (180, 140, 92), "plain", material="cardboard"),
        S("a white kettle", (240, 240, 240), "plain", material="plastic"),
    ),
    "misc": (
        S("a chrome towel rail", (196, 198, 202), "metal", material="chrome"),
        S("a metal curtain rod", (120, 120, 124), "metal", material="metal"),
    ),
    "gym_equipment": (
        S("a black exercise bike", (30, 30, 34), "metal", (200, 30, 30), "metal"),
        S("a set of dumbbells on a rack", (50, 50, 54), "metal", (120, 120, 124), "metal"),
    ),
    "bed": (
        S("a double bed with a white duvet", (240, 240, 238), "fabric", (140, 100, 60), "cotton"),
        S("a wooden bed with a blue cover", (70, 100, 160), "fabric", (140, 96, 58), "wood"),
        S("a bed with a grey blanket", (140, 140, 146), "fabric", (60, 60, 62), "wool"),
    ),
}

# Style group -> mpcat40 label name (groups not listed are themselves mpcat40 names).
GROUP_LABEL = {
    "tiled_wall": "wall", "tiled_floor": "floor", "pillow": "cushion", "office_chair": "chair",
    "armchair": "chair", "coffee_table": "table", "desk": "table", "kitchen_cabinet": "cabinet",
    "wall_cabinet": "cabinet", "wardrobe": "cabinet", "nightstand": "cabinet", "vanity": "cabinet",
    "filing_cabinet": "cabinet", "kitchen_sink": "sink", "tv": "tv_monitor", "monitor": "tv_monitor",
    "ceiling_lamp": "lighting", "floor_lamp": "lighting", "desk_lamp": "lighting", "coat_rack": "furniture",
    "oven": "appliances", "microwave": "appliances", "washing_machine": "appliances",
    "hanging_clothes": "clothes", "books": "objects",
}

# What an object is for, as the captions of images of it say ("people relaxing on the sofa"): one phrase
# per style group, written without other category names. ``affordance_weight`` blends its embedding into
# a method's view of the object (openscene-sim: OpenScene distils OpenSeg, which learnt from image captions
# that describe use; LSeg's closed label names do not). Embedded in one fixed batch of its own
# (:data:`AFFORDANCE_TEXTS`), outside the caption vocabulary.
AFFORDANCES: dict[str, str] = {
    "wall": "a wall that divides the rooms",
    "tiled_wall": "a wall that is easy to wipe clean",
    "floor": "the ground people walk on",
    "tiled_floor": "a surface that is easy to mop",
    "ceiling": "the top of the room overhead",
    "door": "a way to walk through into another room",
    "window": "an opening that lets daylight in",
    "sofa": "a place to lie back and relax",
    "cushion": "something soft to lean on and relax",
    "pillow": "something soft to rest your head on",
    "chair": "a seat to sit on while eating",
    "office_chair": "a seat to sit on while working",
    "armchair": "a comfy seat to sit and relax in",
    "table": "a place to eat meals at",
    "coffee_table": "a low surface to put drinks on",
    "desk": "a place to work and study at",
    "picture": "art to look at",
    "cabinet": "a place to store things in",
    "kitchen_cabinet": "a place to keep dishes and food",
    "wall_cabinet": "a place to keep plates and glasses",
    "wardrobe": "a place to hang up clothes",
    "nightstand": "a place to put a book down at night",
    "vanity": "storage for soap and toiletries",
    "filing_cabinet": "a place to keep documents",
    "chest_of_drawers": "a place to fold clothes away",
    "plant": "greenery to water",
    "sink": "a basin to wash your hands in",
    "kitchen_sink": "a basin to wash the dishes in",
    "toilet": "a place to use the loo",
    "stool": "a small seat to perch on",
    "towel": "cloth to dry yourself with",
    "mirror": "glass to look at yourself in",
    "tv": "a screen to watch films on",
    "monitor": "a screen to work on",
    "shower": "a place to wash under running water",
    "bathtub": "a tub to soak in a long warm bath",
    "counter": "a worktop to prepare food on",
    "fireplace": "a fire to warm up by",
    "ceiling_lamp": "a light that lights up the room",
    "floor_lamp": "a light to read by",
    "desk_lamp": "a light to work by",
    "shelving": "a place to keep books",
    "blinds": "slats that keep the sun out",
    "curtain": "fabric to draw at night",
    "seating": "a seat to put your feet up on",
    "board_panel": "a surface to pin notes on",
    "furniture": "a surface to put things on",
    "coat_rack": "a place to hang coats",
    "appliances": "a machine that keeps food cold",
    "oven": "a machine to bake food in",
    "microwave": "a machine to heat food up",
    "washing_machine": "a machine to wash laundry",
    "clothes": "things to wear",
    "hanging_clothes": "things to wear",
    "books": "stories to read",
    "objects": "small things to keep on a shelf",
    "misc": "metal to hang things on",
    "gym_equipment": "equipment to work out with",
    "bed": "a place to sleep, rest and relax",
}
AFFORDANCE_TEXTS = tuple(dict.fromkeys(AFFORDANCES.values()))

# Which object wins a voxel that several objects' surfaces pass through: higher first
# (then the larger surface area in the voxel). Structure < openings < furniture < things on them.
PRIORITY = {
    "wall": 0, "floor": 0, "ceiling": 0,
    "door": 1, "window": 1,
    "bed": 2, "sofa": 2, "table": 2, "cabinet": 2, "counter": 2, "shelving": 2, "chest_of_drawers": 2,
    "fireplace": 2, "bathtub": 2, "shower": 2, "appliances": 2, "furniture": 2, "gym_equipment": 2,
    "chair": 3, "stool": 3, "seating": 3, "toilet": 3, "sink": 3, "plant": 3,
    "board_panel": 3, "blinds": 3, "curtain": 3, "lighting": 3, "misc": 3,
    "picture": 4, "mirror": 4, "tv_monitor": 4, "cushion": 4, "towel": 4, "clothes": 4, "objects": 4,
}

ROOM_KINDS = ("living", "kitchen", "bedroom", "bathroom", "office")
ROOM_NAMES = {"living": "living room", "kitchen": "kitchen", "bedroom": "bedroom", "bathroom": "bathroom",
              "office": "office"}
# The room-context phrase the simulated methods blend into every voxel of the room.
ROOM_CAPTIONS = {"living": "a living room", "kitchen": "a kitchen", "bedroom": "a bedroom",
                 "bathroom": "a bathroom", "office": "a home office"}


def label_of_group(group: str) -> str:
    """mpcat40 label name of a style group."""
    return GROUP_LABEL.get(group, group)


def all_captions() -> list[str]:
    """The whole caption vocabulary plus the room phrases, in one fixed order."""
    out: list[str] = []
    for styles in STYLES.values():
        out.extend(s.caption for s in styles)
    out.extend(ROOM_CAPTIONS[k] for k in ROOM_KINDS)
    seen: set[str] = set()
    return [c for c in out if not (c in seen or seen.add(c))]
