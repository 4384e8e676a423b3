"""The training room: the train loop, datasets (procedural, real, mixed), losses, the real-capture
split, and per-scene adaptation."""
