task: {name: usb_insertion}
