"""Checks that PNG is a real image WIDTH pixels wide with more than a few colours drawn.
Usage: python check_png.py PNG WIDTH"""
import sys

from PIL import Image

im = Image.open(sys.argv[1]).convert("RGB")
assert im.width == int(sys.argv[2]), im.size
colours = len(set(im.getdata()))
assert colours > 50, colours
print(f"OK {im.size} {colours} colours")
