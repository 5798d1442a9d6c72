task: {name: bimanual_whiteboard_wiping}
