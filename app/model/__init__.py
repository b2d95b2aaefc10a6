"""Qt-free application state: layers, scenes, the document, rendering maths, fit layers."""
